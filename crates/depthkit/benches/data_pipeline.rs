//! Data-pipeline throughput: DIODE-format files -> 256x256 training tensors.
//!
//! Not a test. Usage (a DIODE tree, e.g. from `depthkit synth --size 1024x768`):
//!
//! ```text
//! cargo bench -p depthkit --bench data_pipeline -- <DIODE_DIR> [MAX_SAMPLES]
//! ```
//!
//! Compare with `scripts/reference/bench_data_pipeline.py <DIODE_DIR>` (the tutorial's Python
//! function on the same files).

use std::path::PathBuf;

use depthkit::data::bench::{bench_pipeline, BenchConfig};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let Some(root) = args.first().map(PathBuf::from) else {
        eprintln!("usage: data_pipeline <DIODE_DIR> [MAX_SAMPLES]");
        return;
    };
    let mut cfg = BenchConfig::default();
    if let Some(n) = args.get(1).and_then(|n| n.parse().ok()) {
        cfg.max_samples = n;
    }
    match bench_pipeline(&root, &cfg) {
        Ok(report) => print!("{}", report.to_markdown()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
}
