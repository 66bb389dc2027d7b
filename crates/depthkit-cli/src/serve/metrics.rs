//! The service's counters in the Prometheus text exposition format (version 0.0.4), written
//! here: a few counters, gauges and histograms do not need a metrics framework.
//!
//! Routes are labelled by their template (`/v2/models/{name}/infer`), never by the raw path, so
//! that a client cannot grow the label set.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;

/// Latency buckets in seconds: loopback calls of a tiny model up to a large model on a CPU.
const LATENCY_BUCKETS: &[f64] =
    &[0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

/// A cumulative histogram with fixed upper bounds.
#[derive(Debug, Clone)]
struct Histogram {
    bounds: Vec<f64>,
    /// Observations per bucket (not cumulative), plus one for `+Inf`.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &[f64]) -> Self {
        Self { bounds: bounds.to_vec(), counts: vec![0; bounds.len() + 1], sum: 0.0, count: 0 }
    }

    fn observe(&mut self, v: f64) {
        let i = self.bounds.iter().position(|&b| v <= b).unwrap_or(self.bounds.len());
        self.counts[i] += 1;
        self.sum += v;
        self.count += 1;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cumulative = 0;
        for (i, b) in self.bounds.iter().enumerate() {
            cumulative += self.counts[i];
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cumulative}");
        }
        cumulative += self.counts[self.bounds.len()];
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {cumulative}");
        let braces = |l: &str| if l.is_empty() { String::new() } else { format!("{{{l}}}") };
        let _ = writeln!(out, "{name}_sum{} {}", braces(labels), self.sum);
        let _ = writeln!(out, "{name}_count{} {}", braces(labels), self.count);
    }
}

/// Every number `/metrics` shows.
#[derive(Debug)]
pub struct Metrics {
    /// Requests answered, by (route, method, status).
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    /// Time to the response head, by route.
    latency: Mutex<BTreeMap<String, Histogram>>,
    /// Images per forward pass.
    batch_sizes: Mutex<Histogram>,
    /// Seconds per forward pass (the whole batch).
    inference: Mutex<Histogram>,
    /// Images waiting for the model.
    pub queue_depth: AtomicUsize,
    /// Requests admitted and not yet answered (reading, decoding, queued, encoding).
    pub in_flight: AtomicUsize,
    /// Queued images dropped because their client went away (disconnect or timeout).
    pub cancelled: AtomicU64,
    /// Requests refused because the queue was full.
    pub rejected_full: AtomicU64,
    /// Forward passes that panicked (answered 500; the server kept running).
    pub panics: AtomicU64,
    /// The model is loaded.
    pub ready: AtomicBool,
    started: Instant,
}

/// A poisoned lock only means a panic happened while counting; the counts are still usable.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Metrics {
    pub fn new(max_batch: usize) -> Self {
        let batch_bounds: Vec<f64> = (1..=max_batch).map(|b| b as f64).collect();
        Self {
            requests: Mutex::default(),
            latency: Mutex::default(),
            batch_sizes: Mutex::new(Histogram::new(&batch_bounds)),
            inference: Mutex::new(Histogram::new(LATENCY_BUCKETS)),
            queue_depth: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            cancelled: AtomicU64::new(0),
            rejected_full: AtomicU64::new(0),
            panics: AtomicU64::new(0),
            ready: AtomicBool::new(false),
            started: Instant::now(),
        }
    }

    /// Counts one answered request.
    pub fn observe_request(&self, route: &str, method: &str, status: u16, took: Duration) {
        *lock(&self.requests)
            .entry((route.to_string(), method.to_string(), status))
            .or_insert(0) += 1;
        lock(&self.latency)
            .entry(route.to_string())
            .or_insert_with(|| Histogram::new(LATENCY_BUCKETS))
            .observe(took.as_secs_f64());
    }

    /// Counts one forward pass of `size` images.
    pub fn observe_batch(&self, size: usize, took: Duration) {
        lock(&self.batch_sizes).observe(size as f64);
        lock(&self.inference).observe(took.as_secs_f64());
    }

    /// Requests answered so far (for the closing line).
    pub fn answered(&self) -> u64 {
        lock(&self.requests).values().sum()
    }

    /// The exposition text.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let header = |out: &mut String, name: &str, kind: &str, help: &str| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} {kind}");
        };
        header(&mut out, "depthkit_http_requests_total", "counter", "HTTP requests answered.");
        for ((route, method, status), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                out,
                "depthkit_http_requests_total{{route=\"{}\",method=\"{}\",status=\"{status}\"}} {n}",
                escape(route),
                escape(method)
            );
        }
        header(
            &mut out,
            "depthkit_http_request_duration_seconds",
            "histogram",
            "Time from a request's arrival to its response head.",
        );
        for (route, h) in lock(&self.latency).iter() {
            let labels = format!("route=\"{}\"", escape(route));
            h.write(&mut out, "depthkit_http_request_duration_seconds", &labels);
        }
        header(&mut out, "depthkit_batch_size", "histogram", "Images per forward pass.");
        lock(&self.batch_sizes).write(&mut out, "depthkit_batch_size", "");
        header(
            &mut out,
            "depthkit_inference_duration_seconds",
            "histogram",
            "Time of one forward pass (a whole batch), post-processing included.",
        );
        lock(&self.inference).write(&mut out, "depthkit_inference_duration_seconds", "");
        let gauges: [(&str, &str, u64); 3] = [
            (
                "depthkit_queue_depth",
                "Images waiting for the model.",
                self.queue_depth.load(Ordering::Relaxed) as u64,
            ),
            (
                "depthkit_in_flight_requests",
                "Requests admitted and not yet answered.",
                self.in_flight.load(Ordering::Relaxed) as u64,
            ),
            (
                "depthkit_model_ready",
                "1 once the model is loaded.",
                u64::from(self.ready.load(Ordering::Relaxed)),
            ),
        ];
        for (name, help, v) in gauges {
            header(&mut out, name, "gauge", help);
            let _ = writeln!(out, "{name} {v}");
        }
        let counters: [(&str, &str, &AtomicU64); 3] = [
            (
                "depthkit_cancelled_total",
                "Queued images dropped because their client went away.",
                &self.cancelled,
            ),
            (
                "depthkit_queue_full_total",
                "Requests refused with 429 (queue full).",
                &self.rejected_full,
            ),
            ("depthkit_inference_panics_total", "Forward passes that panicked.", &self.panics),
        ];
        for (name, help, v) in counters {
            header(&mut out, name, "counter", help);
            let _ = writeln!(out, "{name} {}", v.load(Ordering::Relaxed));
        }
        header(&mut out, "depthkit_uptime_seconds", "gauge", "Seconds since the server started.");
        let _ = writeln!(out, "depthkit_uptime_seconds {}", self.started.elapsed().as_secs_f64());
        out
    }
}

/// A label value with `\`, `"` and newlines escaped, as the format requires.
fn escape(v: &str) -> String {
    v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// The middleware that counts every request by route template, method and status.
pub async fn track(State(metrics): State<Arc<Metrics>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().as_str().to_string();
    let start = Instant::now();
    let response = next.run(req).await;
    metrics.observe_request(&route, &method, response.status().as_u16(), start.elapsed());
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let mut h = Histogram::new(&[1.0, 2.0]);
        for v in [0.5, 1.0, 1.5, 7.0] {
            h.observe(v);
        }
        let mut out = String::new();
        h.write(&mut out, "x", "a=\"b\"");
        assert!(out.contains("x_bucket{a=\"b\",le=\"1\"} 2\n"), "{out}");
        assert!(out.contains("x_bucket{a=\"b\",le=\"2\"} 3\n"), "{out}");
        assert!(out.contains("x_bucket{a=\"b\",le=\"+Inf\"} 4\n"), "{out}");
        assert!(out.contains("x_sum{a=\"b\"} 10\n") && out.contains("x_count{a=\"b\"} 4\n"));
    }

    #[test]
    fn requests_render_with_labels() {
        let m = Metrics::new(2);
        m.observe_request("/v1/depth", "POST", 200, Duration::from_millis(3));
        m.observe_request("/v1/depth", "POST", 200, Duration::from_millis(30));
        m.observe_batch(2, Duration::from_millis(20));
        let text = m.render();
        assert!(text.contains(
            "depthkit_http_requests_total{route=\"/v1/depth\",method=\"POST\",status=\"200\"} 2"
        ));
        assert!(text.contains("depthkit_batch_size_bucket{le=\"2\"} 1"), "{text}");
        assert_eq!(escape("a\"b\\c\n"), "a\\\"b\\\\c\\n");
    }
}
