//! A throughput benchmark of the data path: DIODE-format files → training tensors.
//!
//! [`bench_pipeline`] times [`load_sample`] (PNG decode, two `.npy` reads, validation, the
//! percentile, the target and both resizes) over the first samples of a DIODE tree with 1 and
//! more threads, and the full [`Loader`] (batches of candle tensors). It is not a test: the
//! numbers depend on the machine and on its load. `scripts/reference/bench_data_pipeline.py`
//! times the tutorial's Python function on the same files for comparison; `benches/data_pipeline.rs`
//! prints both tables' Rust half.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use candle::Device;

use crate::{Error, Result};

use super::diode::{DiodeIndex, Sample, ScanOptions};
use super::loader::{Loader, LoaderConfig};
use super::target::{load_sample, PreprocessConfig};

/// Benchmark options.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchConfig {
    /// Use at most this many samples (in sorted order; default 64).
    pub max_samples: usize,
    /// Thread counts to time (default: 1 and every available core).
    pub threads: Vec<usize>,
    /// Training size (default 256 × 256).
    pub preprocess: PreprocessConfig,
    /// Passes over the samples per measurement; the best pass counts (default 2).
    pub repeats: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |p| p.get());
        let mut threads = vec![1];
        if cores > 1 {
            threads.push(cores);
        }
        Self { max_samples: 64, threads, preprocess: PreprocessConfig::default(), repeats: 2 }
    }
}

/// One measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    /// What was timed: `load_sample` or `loader` (batches of 8 as tensors).
    pub stage: &'static str,
    /// Threads used.
    pub threads: usize,
    /// Samples processed per pass.
    pub samples: usize,
    /// Seconds of the best pass.
    pub seconds: f64,
    /// Samples per second.
    pub samples_per_sec: f64,
    /// Samples per second per thread.
    pub per_thread: f64,
}

/// The benchmark's result.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchReport {
    /// Source size of the first sample (width, height).
    pub source_size: (usize, usize),
    /// Training size (width, height).
    pub target_size: (usize, usize),
    /// The measurements.
    pub rows: Vec<BenchRow>,
}

impl BenchReport {
    /// A Markdown table of the rows.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "source {}x{} -> {}x{}\n\n| stage | threads | samples | seconds | samples/s | per thread |\n|---|---|---|---|---|---|\n",
            self.source_size.0, self.source_size.1, self.target_size.0, self.target_size.1
        );
        for r in &self.rows {
            s.push_str(&format!(
                "| {} | {} | {} | {:.3} | {:.1} | {:.1} |\n",
                r.stage, r.threads, r.samples, r.seconds, r.samples_per_sec, r.per_thread
            ));
        }
        s
    }
}

/// Runs the benchmark on the DIODE tree at `root`.
pub fn bench_pipeline(root: &Path, cfg: &BenchConfig) -> Result<BenchReport> {
    let opts = ScanOptions { shuffle: false, ..ScanOptions::default() };
    let (index, _) = DiodeIndex::scan_with(root, &opts)?;
    let samples: Vec<Sample> =
        index.into_samples().into_iter().take(cfg.max_samples.max(1)).collect();
    let first = samples.first().ok_or_else(|| Error::dataset(root, "no sample to time"))?;
    let first = super::diode::load_raw(first)?;
    // Warm the page cache so that every pass reads from memory.
    for s in &samples {
        for p in [&s.image, &s.depth, &s.mask] {
            std::fs::read(p).map_err(|e| Error::io(p, e))?;
        }
    }
    let repeats = cfg.repeats.max(1);
    let mut rows = Vec::new();
    for &threads in &cfg.threads {
        let threads = threads.max(1);
        let mut best = f64::INFINITY;
        for _ in 0..repeats {
            best = best.min(time_load(&samples, &cfg.preprocess, threads)?);
        }
        rows.push(row("load_sample", threads, samples.len(), best));
        let lcfg = LoaderConfig {
            batch_size: 8,
            preprocess: cfg.preprocess,
            workers: threads,
            ..LoaderConfig::default()
        };
        let loader = Loader::new(samples.clone(), lcfg, &Device::Cpu)?;
        let mut best = f64::INFINITY;
        for epoch in 0..repeats {
            let start = Instant::now();
            for batch in loader.epoch(epoch as u64) {
                batch?;
            }
            best = best.min(start.elapsed().as_secs_f64());
        }
        rows.push(row("loader", threads, samples.len(), best));
    }
    Ok(BenchReport {
        source_size: (first.width, first.height),
        target_size: (cfg.preprocess.width, cfg.preprocess.height),
        rows,
    })
}

fn row(stage: &'static str, threads: usize, samples: usize, seconds: f64) -> BenchRow {
    let sps = samples as f64 / seconds.max(1e-9);
    BenchRow {
        stage,
        threads,
        samples,
        seconds,
        samples_per_sec: sps,
        per_thread: sps / threads as f64,
    }
}

fn time_load(samples: &[Sample], pre: &PreprocessConfig, threads: usize) -> Result<f64> {
    let next = AtomicUsize::new(0);
    let start = Instant::now();
    let results: Vec<Result<()>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(s) = samples.get(i) else { return Ok(()) };
                        load_sample(s, pre)?;
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(Error::bad_input("bench thread panicked"))))
            .collect()
    });
    let secs = start.elapsed().as_secs_f64();
    results.into_iter().collect::<Result<Vec<()>>>()?;
    Ok(secs)
}
