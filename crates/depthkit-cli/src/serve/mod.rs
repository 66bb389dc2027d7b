//! `depthkit serve`: depth over HTTP, on tokio + axum (the reference: `docs/serve.md`).
//!
//! - [`batcher`]: the queue and the inference thread's loop (dynamic batching, cancellation,
//!   panics caught).
//! - [`input`]: request bodies within the limits, raw or multipart, decoded on the blocking pool.
//! - [`v1`]: `/v1/depth`, `/v1/models`, `/healthz`, `/readyz`.
//! - [`page`]: the web page at `/` and its assets (three.js vendored), in the binary.
//! - [`oip`]: the Open Inference Protocol (KServe v2 / Triton), JSON and binary tensors.
//! - [`metrics`]: `/metrics` in the Prometheus text format, and the middleware that counts.
//! - [`auth`]: the bearer key of `--api-key-file`.
//! - [`error`]: JSON errors with a status and a code.
//!
//! Threads: the async runtime (two threads) only moves bytes; decoding and encoding run on
//! tokio's blocking pool, the network on one dedicated thread that owns the model's forward
//! passes (the tensor kernels use all `--threads` cores from there).

pub mod auth;
pub mod batcher;
pub mod error;
pub mod input;
pub mod metrics;
pub mod oip;
pub mod page;
pub mod v1;

use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::StatusCode;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use depthkit::image_io::ImageLimits;
use depthkit::pipeline::LoadOptions;
use depthkit::{DepthKind, Predictor};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};

use batcher::{Arrivals, Batcher, Done};
use error::ApiError;
use input::Decoded;
use metrics::Metrics;

use crate::Outcome;

/// Everything `depthkit serve` was asked for, checked.
#[derive(Debug, Clone)]
pub struct Config {
    pub host: IpAddr,
    pub port: u16,
    /// The `--model` spec and how to load it.
    pub model: String,
    pub load: LoadOptions,
    /// The name the model answers to (`/v2/models/{name}`).
    pub model_name: String,
    pub max_batch: usize,
    pub max_delay: Duration,
    /// Requests admitted at once.
    pub queue: usize,
    pub max_body: usize,
    pub limits: ImageLimits,
    pub api_key: Option<String>,
    pub timeout: Duration,
    /// How long a client may take to send a request head (`--header-timeout-s`).
    pub header_timeout: Duration,
}

/// The loaded model, as the routes describe it.
#[derive(Debug)]
pub struct ModelInfo {
    pub predictor: Arc<Predictor>,
    pub name: String,
    pub source: String,
    pub kind: DepthKind,
    pub loaded_in: Duration,
}

impl ModelInfo {
    pub fn kind_name(&self) -> &'static str {
        kind_name(self.kind)
    }
}

pub fn kind_name(kind: DepthKind) -> &'static str {
    match kind {
        DepthKind::Relative => "relative",
        DepthKind::Metric => "metric",
    }
}

/// What every handler shares.
pub struct AppState {
    model: OnceLock<ModelInfo>,
    pub model_name: String,
    pub batcher: Batcher,
    pub metrics: Arc<Metrics>,
    pub limits: ImageLimits,
    pub max_body: usize,
    pub max_batch: usize,
    /// `--queue`: the places of `admission`.
    queue: usize,
    admission: Arc<Semaphore>,
}

/// A request's place among the `--queue` admitted ones, given back when it is dropped.
pub struct Admitted {
    permit: OwnedSemaphorePermit,
    /// Its images, announced to the batcher until they are submitted.
    arrivals: Arrivals,
    metrics: Arc<Metrics>,
}

impl Drop for Admitted {
    fn drop(&mut self) {
        self.metrics.in_flight.fetch_sub(1, Ordering::Relaxed);
    }
}

/// One image through the model, with the time each step took.
pub struct Prediction {
    pub done: Done,
    pub decode: Duration,
}

impl AppState {
    /// The model, or 503 while it loads.
    pub fn model(&self) -> Result<&ModelInfo, ApiError> {
        self.model.get().ok_or_else(|| {
            ApiError::unavailable("loading", "the model is still loading", Duration::from_secs(1))
        })
    }

    /// Admits a request for `images` images, or 429 when the queue is full.
    pub fn admit(&self, images: usize) -> Result<Admitted, ApiError> {
        let n = u32::try_from(images).unwrap_or(u32::MAX);
        match self.admission.clone().try_acquire_many_owned(n) {
            Ok(permit) => {
                self.metrics.in_flight.fetch_add(1, Ordering::Relaxed);
                let arrivals = self.batcher.arrivals(images);
                Ok(Admitted { permit, arrivals, metrics: self.metrics.clone() })
            }
            Err(_) => {
                self.metrics.rejected_full.fetch_add(1, Ordering::Relaxed);
                Err(queue_full())
            }
        }
    }

    /// Takes `extra` more places for a request that turned out to carry several images (400
    /// when it carries more than `--queue`: it could never be admitted).
    pub fn grow(&self, admitted: &mut Admitted, extra: usize) -> Result<(), ApiError> {
        if extra >= self.queue {
            return Err(ApiError::bad_request(
                "too_many_images",
                format!(
                    "{} images in one request; this server admits at most {} at once (--queue)",
                    extra + 1,
                    self.queue
                ),
            ));
        }
        let n = u32::try_from(extra).unwrap_or(u32::MAX);
        match self.admission.clone().try_acquire_many_owned(n) {
            Ok(more) => {
                admitted.permit.merge(more);
                admitted.arrivals.announce(extra);
                Ok(())
            }
            Err(_) => {
                self.metrics.rejected_full.fetch_add(1, Ordering::Relaxed);
                Err(queue_full())
            }
        }
    }

    /// Starts decoding an encoded image (503 while the model loads).
    pub fn decode(
        &self,
        bytes: Bytes,
    ) -> Result<impl std::future::Future<Output = Result<Decoded, ApiError>>, ApiError> {
        Ok(input::decode(bytes, self.limits, self.model()?.predictor.clone()))
    }

    /// Queues a decoded image at once; the future gives its result. Dropping the future
    /// before then takes the image out of the queue.
    pub fn submit(
        &self,
        admitted: &mut Admitted,
        decoded: Decoded,
    ) -> Result<impl std::future::Future<Output = Result<Done, ApiError>>, ApiError> {
        let rx = admitted.arrivals.submit(decoded.image, decoded.key)?;
        Ok(async move { rx.await.map_err(|_| ApiError::internal("the inference thread stopped"))? })
    }

    /// Decodes an encoded image and runs it through the model (batched with others).
    pub async fn predict(
        &self,
        admitted: &mut Admitted,
        bytes: Bytes,
    ) -> Result<Prediction, ApiError> {
        let decoded = self.decode(bytes)?.await?;
        let decode = decoded.took;
        let done = self.submit(admitted, decoded)?.await?;
        Ok(Prediction { done, decode })
    }
}

fn queue_full() -> ApiError {
    ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "queue_full",
        "the server's queue is full (--queue); retry later",
    )
    .retry_after(Duration::from_secs(1))
}

/// Builds the routes and the layers around them (outermost first: counting, panics, the
/// request timeout, the key).
pub fn router(state: Arc<AppState>, api_key: Option<String>, timeout: Duration) -> Router {
    let metrics = state.metrics.clone();
    let max_body = state.max_body;
    Router::new()
        .route("/", get(page::index))
        .route("/assets/{*name}", get(page::asset))
        .route("/healthz", get(v1::healthz))
        .route("/readyz", get(v1::readyz))
        .route("/metrics", get(v1::metrics))
        .route("/v1/models", get(v1::models))
        .route("/v1/depth", post(v1::depth))
        .route("/v2", get(oip::server_metadata))
        .route("/v2/health/live", get(oip::live))
        .route("/v2/health/ready", get(oip::ready))
        .route("/v2/models/{name}", get(oip::model_metadata))
        .route("/v2/models/{name}/ready", get(oip::model_ready))
        .route("/v2/models/{name}/infer", post(oip::infer))
        .route("/v2/models/{name}/versions/{version}", get(oip::version_metadata))
        .route("/v2/models/{name}/versions/{version}/ready", get(oip::version_ready))
        .route("/v2/models/{name}/versions/{version}/infer", post(oip::version_infer))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
        // Multipart reads obey this; raw bodies are limited as they are read.
        .layer(DefaultBodyLimit::max(max_body))
        .layer(middleware::from_fn_with_state((Arc::new(api_key), max_body), auth::require))
        .layer(middleware::from_fn_with_state(timeout, time_limit))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(panicked))
        .layer(middleware::from_fn_with_state(metrics, metrics::track))
}

async fn not_found(State(state): State<Arc<AppState>>, req: Request) -> ApiError {
    let path = req.uri().path().to_string();
    let e = ApiError::new(StatusCode::NOT_FOUND, "not_found", format!("no route {path}"));
    let e = if path.starts_with("/v2") { e.v2() } else { e };
    input::refuse(req, state.max_body, e).await
}

async fn method_not_allowed(State(state): State<Arc<AppState>>, req: Request) -> ApiError {
    let e = ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{} is not allowed on {}", req.method(), req.uri().path()),
    );
    input::refuse(req, state.max_body, e).await
}

/// 503 for a request that takes longer than `--request-timeout-s`; dropping its future also
/// drops its queued image.
async fn time_limit(State(limit): State<Duration>, req: Request, next: Next) -> Response {
    let v2 = req.uri().path().starts_with("/v2");
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(response) => response,
        Err(_) => {
            let e = ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "timeout",
                format!("no answer within {} s (--request-timeout-s)", limit.as_secs_f64()),
            )
            .retry_after(Duration::from_secs(1));
            if v2 { e.v2() } else { e }.into_response()
        }
    }
}

fn panicked(_: Box<dyn std::any::Any + Send + 'static>) -> Response {
    ApiError::internal("the request handler panicked (the server keeps running)").into_response()
}

/// The model's name from its spec: the last path component of a hub id, folder or checkpoint
/// (without `@revision` or a checkpoint's extension), in `[A-Za-z0-9._-]`.
pub fn default_model_name(spec: &str) -> String {
    let base = spec.split('@').next().unwrap_or(spec).trim_end_matches('/');
    let last = base.rsplit('/').next().unwrap_or(base);
    let last = [".pth", ".safetensors", ".pt"]
        .iter()
        .find_map(|ext| last.strip_suffix(ext))
        .unwrap_or(last);
    let name: String = last
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '-' })
        .collect();
    if name.is_empty() || name.chars().all(|c| c == '.') {
        "depthkit".to_string()
    } else {
        name
    }
}

/// Why the server stopped.
#[derive(Debug, Clone)]
enum Stop {
    Signal(&'static str),
    LoadFailed(String),
}

/// Runs the server until SIGINT or SIGTERM, then finishes what was admitted and returns.
pub fn run(cfg: Config) -> anyhow::Result<Outcome> {
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        // Decoding and encoding: more threads than cores would only queue for them.
        .max_blocking_threads(cores.max(2))
        .thread_name("depthkit-http")
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(serve(cfg))
}

async fn serve(cfg: Config) -> anyhow::Result<Outcome> {
    let addr = SocketAddr::new(cfg.host, cfg.port);
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("cannot listen on {addr} (--host, --port)"))?;
    let local = listener.local_addr()?;
    if !cfg.host.is_loopback() && cfg.api_key.is_none() {
        eprintln!(
            "warning: listening on {local}, reachable from other machines, with no \
             --api-key-file: anyone who can reach it can use it"
        );
    }
    let metrics = Arc::new(Metrics::new(cfg.max_batch));
    let state = Arc::new(AppState {
        model: OnceLock::new(),
        model_name: cfg.model_name.clone(),
        batcher: Batcher::new(cfg.max_batch, cfg.max_delay, metrics.clone()),
        metrics: metrics.clone(),
        limits: cfg.limits,
        max_body: cfg.max_body,
        max_batch: cfg.max_batch,
        queue: cfg.queue,
        admission: Arc::new(Semaphore::new(cfg.queue)),
    });
    let (stop_tx, stop_rx) = watch::channel(None::<Stop>);
    let worker = spawn_inference_thread(&cfg, state.clone(), stop_tx.clone())?;
    tokio::spawn(watch_signals(stop_tx));
    let app = router(state.clone(), cfg.api_key.clone(), cfg.timeout);
    // The line tests and scripts wait for (with --port 0 it tells the port).
    eprintln!("depthkit serve: listening on http://{local} (loading model {})", cfg.model);

    let server = accept(listener, app, cfg.header_timeout, stop_rx.clone());
    // Admitted requests finish within the request timeout; a client that never sends its
    // request does not hold the exit up beyond that.
    let mut stopped = stop_rx.clone();
    let give_up = async move {
        let _ = stopped.wait_for(|s| s.is_some()).await;
        tokio::time::sleep(cfg.timeout + Duration::from_secs(2)).await;
    };
    tokio::select! {
        () = server => {}
        () = give_up => eprintln!("warning: connections still open after the request timeout; closing them"),
    }
    state.batcher.close();
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    let reason = stop_rx.borrow().clone();
    match reason {
        Some(Stop::LoadFailed(e)) => Err(anyhow::anyhow!(e)),
        Some(Stop::Signal(name)) => {
            eprintln!("{name}: stopped after answering {} request(s)", metrics.answered());
            Ok(Outcome::Success)
        }
        None => Ok(Outcome::Success),
    }
}

/// Serves connections until the stop signal, then waits for the open ones to finish.
///
/// hyper's HTTP/1 server under the router (what `axum::serve` does, plus a timer): a client
/// that has not sent a whole request head within `header_timeout` is disconnected, so a
/// stalled or idle connection holds no place for long. On the stop signal the listener
/// closes and each connection answers its request in progress, then closes.
async fn accept(
    listener: tokio::net::TcpListener,
    app: Router,
    header_timeout: Duration,
    stop: watch::Receiver<Option<Stop>>,
) {
    // Each connection holds a receiver; `closed()` resolves once all have finished.
    let (open_tx, open_rx) = watch::channel(());
    let mut stopping = stop.clone();
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(_) => {
                    // Out of file descriptors, or a connection reset before it was accepted:
                    // try again shortly rather than spin.
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    continue;
                }
            },
            () = stopped(&mut stopping) => break,
        };
        let _ = stream.set_nodelay(true);
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        let mut stop = stop.clone();
        let open = open_rx.clone();
        tokio::spawn(async move {
            let mut http = hyper::server::conn::http1::Builder::new();
            http.timer(hyper_util::rt::TokioTimer::new()).header_read_timeout(header_timeout);
            let conn = http.serve_connection(hyper_util::rt::TokioIo::new(stream), service);
            tokio::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                () = stopped(&mut stop) => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
            drop(open);
        });
    }
    drop(listener);
    drop(open_rx);
    open_tx.closed().await;
}

/// Resolves once the server is told to stop (the watch's guard is not held past it).
async fn stopped(stop: &mut watch::Receiver<Option<Stop>>) {
    let _ = stop.wait_for(|s| s.is_some()).await;
}

/// Loads the model, then runs the batches until the queue closes.
fn spawn_inference_thread(
    cfg: &Config,
    state: Arc<AppState>,
    stop: watch::Sender<Option<Stop>>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let (spec, opts) = (cfg.model.clone(), cfg.load.clone());
    let thread = std::thread::Builder::new().name("depthkit-infer".into()).spawn(move || {
        let start = Instant::now();
        let predictor = match Predictor::open(&spec, &opts) {
            Ok(p) => Arc::new(p),
            Err(e) => {
                let message = format!("loading model {spec}: {e}");
                let _ = stop.send(Some(Stop::LoadFailed(message)));
                return;
            }
        };
        let info = ModelInfo {
            predictor: predictor.clone(),
            name: state.model_name.clone(),
            source: predictor.source(),
            kind: predictor.kind(),
            loaded_in: start.elapsed(),
        };
        eprintln!(
            "depthkit serve: model {} ({}, {}) loaded in {:.2} s; ready",
            info.name,
            info.source,
            info.kind_name(),
            info.loaded_in.as_secs_f64()
        );
        let _ = state.model.set(info);
        state.metrics.ready.store(true, Ordering::Relaxed);
        state.batcher.run(&*predictor);
    })?;
    Ok(thread)
}

/// Stops the server on the first SIGINT or SIGTERM; a second one exits at once (130).
async fn watch_signals(stop: watch::Sender<Option<Stop>>) {
    let mut signals = Signals::install();
    let name = signals.next().await;
    eprintln!(
        "{name}: stopping: no new connections; finishing the admitted requests (again to quit now)"
    );
    let _ = stop.send(Some(Stop::Signal(name)));
    let again = signals.next().await;
    eprintln!("{again} again: exiting now");
    std::process::exit(130);
}

/// SIGTERM and SIGINT, listened to from startup on.
struct Signals {
    #[cfg(unix)]
    streams: Option<(tokio::signal::unix::Signal, tokio::signal::unix::Signal)>,
}

impl Signals {
    #[cfg(unix)]
    fn install() -> Self {
        use tokio::signal::unix::{signal, SignalKind};
        match (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) {
            (Ok(term), Ok(int)) => Self { streams: Some((term, int)) },
            _ => {
                eprintln!("warning: cannot install the SIGTERM/SIGINT handlers");
                Self { streams: None }
            }
        }
    }

    #[cfg(unix)]
    async fn next(&mut self) -> &'static str {
        let Some((term, int)) = self.streams.as_mut() else {
            return std::future::pending().await;
        };
        tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
        }
    }

    #[cfg(not(unix))]
    fn install() -> Self {
        Self {}
    }

    #[cfg(not(unix))]
    async fn next(&mut self) -> &'static str {
        let _ = tokio::signal::ctrl_c().await;
        "Ctrl-C"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_names() {
        assert_eq!(
            default_model_name("depth-anything/Depth-Anything-V2-Small-hf@main"),
            "Depth-Anything-V2-Small-hf"
        );
        assert_eq!(default_model_name("models/tiny-relative/"), "tiny-relative");
        assert_eq!(default_model_name("/x/depth_anything_v2_vits.pth"), "depth_anything_v2_vits");
        assert_eq!(default_model_name("runs/my run"), "my-run");
        assert_eq!(default_model_name(".."), "depthkit");
    }
}
