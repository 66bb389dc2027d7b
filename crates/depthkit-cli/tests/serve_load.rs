//! A bounded load test of `depthkit serve` on loopback: concurrent clients mixing good images
//! with every kind of bad input; every request is answered, the good answers are
//! `depthkit predict`'s, the server stays up. Then throughput with and without batching.
//!
//! It prints latency percentiles, throughput and peak memory (`cargo test --test serve_load --
//! --nocapture`). For numbers from a real model size: `SERVE_LOAD_MODEL=<model dir>`
//! (default: the micro fixture with a 70-pixel size rule), `SERVE_LOAD_CLIENTS` (8) and
//! `SERVE_LOAD_REQUESTS` (requests per client in the throughput runs, 12), in a release
//! build (`cargo test --release ...`).

#[macro_use]
mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::http::{self, get};
use common::server::{self, fast_model, fixture_image, Server};
use common::{depthkit, stderr};

/// One kind of request and what it must get.
struct Kind {
    name: &'static str,
    content_type: &'static str,
    body: Arc<Vec<u8>>,
    /// The status it must get (429 is always allowed: the queue may be full).
    status: u16,
    /// For good images: `depthkit predict`'s `.npy` bytes and values.
    expected: Option<(Vec<u8>, Vec<f32>)>,
    /// Declare this many bytes and send nothing unless asked (`Expect: 100-continue`).
    declared: Option<usize>,
}

struct Outcome {
    kind: usize,
    status: u16,
    latency: Duration,
    batch: Option<usize>,
    body: Vec<u8>,
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn model(dir: &Path) -> PathBuf {
    std::env::var_os("SERVE_LOAD_MODEL").map_or_else(|| fast_model(dir), PathBuf::from)
}

/// `depthkit predict`'s `.npy` for a good image.
fn expected(model: &Path, dir: &Path, name: &str, bytes: &[u8]) -> (Vec<u8>, Vec<f32>) {
    let image = dir.join(name);
    std::fs::write(&image, bytes).unwrap();
    let out = dir.join(format!("out-{name}"));
    let o = depthkit(args!["predict", "-q", "--model", model, "--out", out, image]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stem = Path::new(name).file_stem().unwrap().to_str().unwrap();
    let npy = out.join(format!("{stem}.npy"));
    (std::fs::read(&npy).unwrap(), depthkit::npy::read_npy(&npy).unwrap().data)
}

fn good(name: &'static str, model: &Path, dir: &Path, bytes: Vec<u8>) -> Kind {
    let expected = expected(model, dir, name, &bytes);
    Kind {
        name,
        content_type: "image/png",
        body: Arc::new(bytes),
        status: 200,
        expected: Some(expected),
        declared: None,
    }
}

fn bad(name: &'static str, content_type: &'static str, body: Vec<u8>, status: u16) -> Kind {
    Kind { name, content_type, body: Arc::new(body), status, expected: None, declared: None }
}

/// `clients` threads each send `per_client` requests, request `k` of kind `pick(k)`.
fn load(
    addr: &str,
    kinds: &Arc<Vec<Kind>>,
    clients: usize,
    per_client: usize,
    pick: fn(usize) -> usize,
) -> (Vec<Outcome>, Duration) {
    let start = Instant::now();
    let threads: Vec<_> = (0..clients)
        .map(|c| {
            let (addr, kinds) = (addr.to_string(), kinds.clone());
            std::thread::spawn(move || {
                (0..per_client)
                    .map(|j| {
                        let k = pick(c + clients * j) % kinds.len();
                        let kind = &kinds[k];
                        let t = Instant::now();
                        let r = match kind.declared {
                            Some(n) => http::post_expecting(&addr, "/v1/depth", n),
                            None => http::request(
                                &addr,
                                "POST",
                                "/v1/depth",
                                &[("Content-Type", kind.content_type)],
                                &kind.body,
                            ),
                        }
                        .unwrap_or_else(|e| panic!("{}: no answer: {e}", kind.name));
                        let batch = r.header("x-depthkit-batch-size").and_then(|b| b.parse().ok());
                        Outcome {
                            kind: k,
                            status: r.status,
                            latency: t.elapsed(),
                            batch,
                            body: r.body,
                        }
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let outcomes =
        threads.into_iter().flat_map(|t| t.join().expect("a client thread panicked")).collect();
    (outcomes, start.elapsed())
}

/// Checks each answer against its kind; returns the latencies of the good ones.
fn check(kinds: &[Kind], outcomes: &[Outcome]) -> Vec<Duration> {
    let mut good = Vec::new();
    for o in outcomes {
        let kind = &kinds[o.kind];
        if o.status == 429 {
            continue;
        }
        assert_eq!(o.status, kind.status, "{}: {}", kind.name, String::from_utf8_lossy(&o.body));
        let Some((bytes, values)) = &kind.expected else { continue };
        good.push(o.latency);
        if o.batch == Some(1) {
            assert!(o.body == *bytes, "{}: not predict's .npy", kind.name);
        } else {
            // Batched: the same up to f32 rounding (the kernels may pick other blockings).
            let got = depthkit::npy::parse_npy(&o.body).unwrap().data;
            let scale = values.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
            let worst = got.iter().zip(values).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(
                got.len() == values.len() && worst <= 1e-4 * scale,
                "{}: off by {worst}",
                kind.name
            );
        }
    }
    good
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn summary(label: &str, mut lat: Vec<Duration>, wall: Duration, metrics: &str) -> f64 {
    lat.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1000.0;
    let sum = sample(metrics, "depthkit_batch_size_sum");
    let count = sample(metrics, "depthkit_batch_size_count");
    let throughput = lat.len() as f64 / wall.as_secs_f64();
    println!(
        "{label}: {} good answers in {:.2} s: {throughput:.1} images/s, p50 {:.1} ms, p99 {:.1} ms, \
         mean batch {:.2}",
        lat.len(),
        wall.as_secs_f64(),
        ms(percentile(&lat, 0.5)),
        ms(percentile(&lat, 0.99)),
        sum / count.max(1.0)
    );
    throughput
}

fn sample(text: &str, name: &str) -> f64 {
    text.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok()).unwrap_or(0.0)
}

#[test]
fn mixed_traffic_is_all_answered_and_batching_helps() {
    let dir = tempfile::tempdir().unwrap();
    let model = model(dir.path());
    let jpeg = fixture_image("rgb_800x600.jpg");
    let small =
        server::png(&image::RgbImage::from_fn(96, 64, |x, y| image::Rgb([x as u8, y as u8, 128])));
    let mut kinds = vec![
        good("photo.png", &model, dir.path(), fixture_image("rgb_640x480.png")),
        good("portrait.png", &model, dir.path(), fixture_image("portrait_300x450.png")),
        good("small.png", &model, dir.path(), small),
        bad("truncated", "image/jpeg", jpeg[..jpeg.len() / 2].to_vec(), 400),
        bad("zero bytes", "image/png", Vec::new(), 400),
        bad("bomb", "image/png", server::bomb_png(60_000, 60_000), 400),
        bad("sliver", "image/png", server::png(&image::RgbImage::new(1, 10_000)), 422),
        bad("wrong type", "text/plain", fixture_image("rgb_640x480.png"), 415),
        bad("oversized", "image/png", Vec::new(), 413),
    ];
    kinds[8].declared = Some((1 << 20) + 1);
    let kinds = Arc::new(kinds);

    // 1. Abuse: 12 clients, 240 requests, half of them good.
    let mut s = Server::start(args!["--model", model, "--max-body-mb", "1", "--max-batch", "4"]);
    let half_good = |k: usize| if k.is_multiple_of(2) { (k / 2) % 3 } else { 3 + (k / 2) % 6 };
    let (outcomes, wall) = load(&s.addr, &kinds, 12, 20, half_good);
    assert_eq!(outcomes.len(), 240);
    let good = check(&kinds, &outcomes);
    let refused = outcomes.iter().filter(|o| o.status == 429).count();
    assert!(s.alive(), "the server died:\n{}", s.log());
    assert_eq!(get(&s.addr, "/healthz").status, 200);
    let metrics = get(&s.addr, "/metrics").text();
    summary("mixed, 12 clients", good, wall, &metrics);
    println!(
        "mixed: {} requests answered ({refused} with 429); peak RSS {} MiB",
        outcomes.len(),
        s.peak_rss_kib().map_or_else(|| "?".into(), |k| format!("{:.0}", k as f64 / 1024.0))
    );
    drop(s);

    // 2. Throughput of one image size, without and with batching.
    let clients = env_usize("SERVE_LOAD_CLIENTS", 8);
    let per_client = env_usize("SERVE_LOAD_REQUESTS", 12);
    let mut rates = Vec::new();
    for max_batch in ["1", "4"] {
        let s = Server::start(args!["--model", model, "--max-batch", max_batch]);
        let (outcomes, wall) = load(&s.addr, &kinds, clients, per_client, |_| 0);
        assert!(outcomes.iter().all(|o| o.status == 200), "a throughput request failed");
        let good = check(&kinds, &outcomes);
        let metrics = get(&s.addr, "/metrics").text();
        let label = format!("--max-batch {max_batch}, {clients} clients");
        rates.push(summary(&label, good, wall, &metrics));
        if max_batch != "1" {
            let (sum, count) = (
                sample(&metrics, "depthkit_batch_size_sum"),
                sample(&metrics, "depthkit_batch_size_count"),
            );
            assert!(sum > count, "no forward pass held more than one image:\n{metrics}");
        }
    }
    println!("batching: {:.2}x the throughput of --max-batch 1", rates[1] / rates[0]);
}
