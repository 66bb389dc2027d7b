//! The queue between the HTTP handlers and the model, and the loop of the thread that runs it.
//!
//! A request announces its images when it is admitted ([`Batcher::arrivals`]), decodes them,
//! then submits each with its input size (the size the network sees) and awaits the answer.
//! The inference thread takes the oldest image and gathers queued images of the same input
//! size, up to `max_batch`, then runs them as one forward pass ([`Predictor::predict_batch`]).
//! It waits for more only while announced images are still on their way, and at most
//! `max_delay` after the oldest one arrived: a lone request runs at once, concurrent ones
//! share passes.
//!
//! A handler that goes away (its client disconnected, or the request timed out) drops its
//! receiver; its image is then removed from the queue before any work is spent on it.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use depthkit::pipeline::DepthMap;
use depthkit::Predictor;
use image::RgbImage;
use tokio::sync::oneshot;

use super::error::{self, ApiError};
use super::metrics::Metrics;

/// What the inference thread runs: the library's [`Predictor`], or a stand-in in tests.
pub trait Model {
    fn predict_batch(&self, images: &[RgbImage]) -> depthkit::Result<Vec<DepthMap>>;
}

impl Model for Predictor {
    fn predict_batch(&self, images: &[RgbImage]) -> depthkit::Result<Vec<DepthMap>> {
        Predictor::predict_batch(self, images)
    }
}

/// An image that went through the model.
#[derive(Debug)]
pub struct Done {
    /// The decoded image, handed back for outputs that show it (side by side).
    pub image: RgbImage,
    pub depth: DepthMap,
    /// Images in the forward pass this one ran in.
    pub batch_size: usize,
    /// From the queue to the start of its forward pass.
    pub queued: Duration,
    /// Its forward pass (the whole batch's).
    pub infer: Duration,
}

type Reply = oneshot::Sender<Result<Done, ApiError>>;

struct Job {
    image: RgbImage,
    /// The network's input size: only images with equal keys share a forward pass.
    key: (usize, usize),
    reply: Reply,
    enqueued: Instant,
}

#[derive(Default)]
struct Queue {
    jobs: VecDeque<Job>,
    /// Images announced by admitted requests and not yet submitted (being read or decoded).
    arriving: usize,
    closed: bool,
}

struct Shared {
    queue: Mutex<Queue>,
    wake: Condvar,
    max_batch: usize,
    max_delay: Duration,
    metrics: Arc<Metrics>,
}

/// The handle handlers submit to and the inference thread runs; clones share one queue.
#[derive(Clone)]
pub struct Batcher {
    shared: Arc<Shared>,
}

/// The images a request announced and has not submitted yet; dropping it withdraws them.
pub struct Arrivals {
    batcher: Batcher,
    left: usize,
}

impl Arrivals {
    /// Announces `n` more images.
    pub fn announce(&mut self, n: usize) {
        self.batcher.lock().arriving += n;
        self.left += n;
    }

    /// Queues `image` (whose network input size is `key`) as one of the announced images.
    ///
    /// # Errors
    /// 503 once the batcher is closed (the server is stopping).
    pub fn submit(
        &mut self,
        image: RgbImage,
        key: (usize, usize),
    ) -> Result<oneshot::Receiver<Result<Done, ApiError>>, ApiError> {
        let counted = self.left > 0;
        self.left = self.left.saturating_sub(1);
        self.batcher.push(image, key, counted)
    }
}

impl Drop for Arrivals {
    fn drop(&mut self) {
        if self.left > 0 {
            let mut q = self.batcher.lock();
            q.arriving = q.arriving.saturating_sub(self.left);
            drop(q);
            self.batcher.shared.wake.notify_all();
        }
    }
}

impl Batcher {
    pub fn new(max_batch: usize, max_delay: Duration, metrics: Arc<Metrics>) -> Self {
        let shared = Shared {
            queue: Mutex::default(),
            wake: Condvar::new(),
            max_batch: max_batch.max(1),
            max_delay,
            metrics,
        };
        Self { shared: Arc::new(shared) }
    }

    fn lock(&self) -> MutexGuard<'_, Queue> {
        // The queue stays consistent across a panic: every change is one push or removal.
        self.shared.queue.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues `image` (whose network input size is `key`) unannounced (the tests' shortcut).
    #[cfg(test)]
    fn submit(
        &self,
        image: RgbImage,
        key: (usize, usize),
    ) -> Result<oneshot::Receiver<Result<Done, ApiError>>, ApiError> {
        self.push(image, key, false)
    }

    /// Queues a job; `announced` takes it off the arriving count in the same step.
    fn push(
        &self,
        image: RgbImage,
        key: (usize, usize),
        announced: bool,
    ) -> Result<oneshot::Receiver<Result<Done, ApiError>>, ApiError> {
        let (reply, rx) = oneshot::channel();
        let mut q = self.lock();
        if announced {
            q.arriving = q.arriving.saturating_sub(1);
        }
        if q.closed {
            drop(q);
            self.shared.wake.notify_all();
            return Err(ApiError::unavailable(
                "stopping",
                "the server is shutting down",
                Duration::from_secs(1),
            ));
        }
        q.jobs.push_back(Job { image, key, reply, enqueued: Instant::now() });
        self.shared.metrics.queue_depth.store(q.jobs.len(), Ordering::Relaxed);
        drop(q);
        self.shared.wake.notify_all();
        Ok(rx)
    }

    /// Announces `n` images that an admitted request will submit (or give up on) soon.
    pub fn arrivals(&self, n: usize) -> Arrivals {
        self.lock().arriving += n;
        Arrivals { batcher: self.clone(), left: n }
    }

    /// Refuses new images; the inference thread finishes the queued ones, then returns.
    pub fn close(&self) {
        self.lock().closed = true;
        self.shared.wake.notify_all();
    }

    /// The inference thread's loop: batches until closed and drained.
    pub fn run(&self, model: &dyn Model) {
        while let Some(batch) = self.next_batch() {
            self.execute(model, batch);
        }
    }

    /// Drops the jobs whose handlers are gone, counting them.
    fn drop_cancelled(&self, q: &mut Queue) {
        let before = q.jobs.len();
        q.jobs.retain(|j| !j.reply.is_closed());
        let gone = before - q.jobs.len();
        if gone > 0 {
            self.shared.metrics.cancelled.fetch_add(gone as u64, Ordering::Relaxed);
        }
    }

    /// Waits for the next batch: the oldest job and the queued jobs of its input size, once
    /// there are `max_batch` of them or the oldest has waited `max_delay`. `None` when closed
    /// and empty.
    fn next_batch(&self) -> Option<Vec<Job>> {
        let mut q = self.lock();
        loop {
            self.drop_cancelled(&mut q);
            let Some(first) = q.jobs.front() else {
                if q.closed {
                    return None;
                }
                q = self.shared.wake.wait(q).unwrap_or_else(|p| p.into_inner());
                continue;
            };
            let key = first.key;
            let deadline = first.enqueued + self.shared.max_delay;
            let same = q.jobs.iter().filter(|j| j.key == key).count();
            let now = Instant::now();
            let more_coming = q.arriving > 0 && !q.closed;
            if same < self.shared.max_batch && now < deadline && more_coming {
                // Woken by a new job, an arrival given up, a close, or the deadline.
                q = self
                    .shared
                    .wake
                    .wait_timeout(q, deadline - now)
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
                continue;
            }
            let mut batch = Vec::with_capacity(same.min(self.shared.max_batch));
            let mut i = 0;
            while i < q.jobs.len() && batch.len() < self.shared.max_batch {
                if q.jobs[i].key == key {
                    batch.extend(q.jobs.remove(i));
                } else {
                    i += 1;
                }
            }
            self.shared.metrics.queue_depth.store(q.jobs.len(), Ordering::Relaxed);
            return Some(batch);
        }
    }

    /// Runs one batch and answers its jobs. A failed or panicking batch of several images is
    /// run again image by image, so that one bad image fails alone.
    fn execute(&self, model: &dyn Model, mut batch: Vec<Job>) {
        let started = Instant::now();
        let images: Vec<RgbImage> =
            batch.iter_mut().map(|j| std::mem::take(&mut j.image)).collect();
        let outcome = self.forward(model, &images);
        let infer = started.elapsed();
        let n = batch.len();
        match outcome {
            Ok(depths) => {
                self.shared.metrics.observe_batch(n, infer);
                for ((job, image), depth) in batch.into_iter().zip(images).zip(depths) {
                    let done = Done {
                        image,
                        depth,
                        batch_size: n,
                        queued: started.saturating_duration_since(job.enqueued),
                        infer,
                    };
                    // A receiver dropped meanwhile: the client left during the forward pass.
                    let _ = job.reply.send(Ok(done));
                }
            }
            Err(_) if n > 1 => {
                for (mut job, image) in batch.into_iter().zip(images) {
                    job.image = image;
                    self.execute(model, vec![job]);
                }
            }
            Err(e) => {
                for job in batch {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }

    /// The forward pass, with a panic turned into a 500 (the model itself is read-only, so
    /// the next batch can use it).
    fn forward(&self, model: &dyn Model, images: &[RgbImage]) -> Result<Vec<DepthMap>, ApiError> {
        match catch_unwind(AssertUnwindSafe(|| model.predict_batch(images))) {
            Ok(Ok(depths)) if depths.len() == images.len() => Ok(depths),
            Ok(Ok(_)) => Err(ApiError::internal("the model returned the wrong number of maps")),
            Ok(Err(e)) => Err(error::from_library(e)),
            Err(panic) => {
                self.shared.metrics.panics.fetch_add(1, Ordering::Relaxed);
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                Err(ApiError::internal(format!("prediction panicked: {what}")))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use depthkit::DepthKind;

    /// Records the batch sizes it sees; panics on images 13 pixels wide.
    #[derive(Default)]
    struct Fake {
        batches: Mutex<Vec<usize>>,
    }

    impl Model for Fake {
        fn predict_batch(&self, images: &[RgbImage]) -> depthkit::Result<Vec<DepthMap>> {
            self.batches.lock().unwrap().push(images.len());
            assert!(images.iter().all(|i| i.width() != 13), "a test panic");
            Ok(images
                .iter()
                .map(|i| DepthMap {
                    width: i.width() as usize,
                    height: i.height() as usize,
                    data: vec![i.width() as f32; (i.width() * i.height()) as usize],
                    kind: DepthKind::Relative,
                })
                .collect())
        }
    }

    fn batcher(max_batch: usize) -> (Batcher, Arc<Metrics>) {
        let metrics = Arc::new(Metrics::new(max_batch));
        (Batcher::new(max_batch, Duration::from_millis(5), metrics.clone()), metrics)
    }

    fn submit(b: &Batcher, w: u32) -> oneshot::Receiver<Result<Done, ApiError>> {
        b.submit(RgbImage::new(w, 2), (2, w as usize)).unwrap()
    }

    #[test]
    fn same_sizes_share_a_pass_up_to_max_batch() {
        let (b, _) = batcher(4);
        let a: Vec<_> = (0..5).map(|_| submit(&b, 3)).collect();
        let other = submit(&b, 4);
        b.close();
        let fake = Fake::default();
        b.run(&fake);
        let sizes: Vec<usize> =
            a.into_iter().map(|rx| rx.blocking_recv().unwrap().unwrap().batch_size).collect();
        assert_eq!(sizes, [4, 4, 4, 4, 1]);
        let done = other.blocking_recv().unwrap().unwrap();
        assert_eq!((done.batch_size, done.depth.data[0]), (1, 4.0));
        assert_eq!(*fake.batches.lock().unwrap(), [4, 1, 1]);
    }

    #[test]
    fn a_gone_client_costs_no_work() {
        let (b, metrics) = batcher(4);
        drop(submit(&b, 3));
        let kept = submit(&b, 3);
        b.close();
        let fake = Fake::default();
        b.run(&fake);
        assert_eq!(kept.blocking_recv().unwrap().unwrap().batch_size, 1);
        assert_eq!(*fake.batches.lock().unwrap(), [1]);
        assert_eq!(metrics.cancelled.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn a_panic_fails_its_image_alone() {
        let (b, metrics) = batcher(4);
        let bad = b.submit(RgbImage::new(13, 2), (2, 3)).unwrap();
        let good = submit(&b, 3);
        b.close();
        let fake = Fake::default();
        b.run(&fake);
        let err = bad.blocking_recv().unwrap().unwrap_err();
        assert_eq!(err.status, axum::http::StatusCode::INTERNAL_SERVER_ERROR);
        assert!(err.message.contains("a test panic"), "{}", err.message);
        assert_eq!(good.blocking_recv().unwrap().unwrap().batch_size, 1);
        // The pair, then each alone.
        assert_eq!(*fake.batches.lock().unwrap(), [2, 1, 1]);
        assert_eq!(metrics.panics.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn an_announced_image_is_waited_for() {
        let metrics = Arc::new(Metrics::new(4));
        let b = Batcher::new(4, Duration::from_secs(30), metrics);
        let worker = b.clone();
        let t = std::thread::spawn(move || worker.run(&Fake::default()));
        let mut coming = b.arrivals(2);
        let first = coming.submit(RgbImage::new(3, 2), (2, 3)).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        let second = coming.submit(RgbImage::new(3, 2), (2, 3)).unwrap();
        assert_eq!(first.blocking_recv().unwrap().unwrap().batch_size, 2);
        assert_eq!(second.blocking_recv().unwrap().unwrap().batch_size, 2);
        // One announced image given up: the lone one runs without waiting the 30 s.
        let mut coming = b.arrivals(2);
        let lone = coming.submit(RgbImage::new(3, 2), (2, 3)).unwrap();
        drop(coming);
        assert_eq!(lone.blocking_recv().unwrap().unwrap().batch_size, 1);
        b.close();
        t.join().unwrap();
    }

    #[test]
    fn a_lone_image_runs_at_once_and_close_stops_the_loop() {
        let (b, _) = batcher(4);
        let worker = b.clone();
        let t = std::thread::spawn(move || worker.run(&Fake::default()));
        let start = Instant::now();
        let done = submit(&b, 3).blocking_recv().unwrap().unwrap();
        assert_eq!(done.batch_size, 1);
        assert!(start.elapsed() < Duration::from_secs(2));
        b.close();
        t.join().unwrap();
        assert_eq!(b.submit(RgbImage::new(1, 1), (1, 1)).unwrap_err().code, "stopping");
    }
}
