//! The learning check of `tests/train_run.rs` for any data seed and configuration, with the
//! five worst validation images: a diagnostic for how robust the 2× bar is.
//!
//! ```text
//! LC_SEED=42 LC_DIR=/tmp/lc42 [LC_RUN=run] [LC_CFG='{"epochs": 24}'] \
//!     cargo run --release -p depthkit --example learncheck
//! ```
//! `LC_SEED` is the synthetic data seed (42 is the demo's, 7 the test's); the data (`LC_SCENES`
//! scenes per domain, default 64 like the demo, 128×96) is generated into `LC_DIR/data` unless it exists; the tiny preset, with the
//! top-level fields of `LC_CFG` replaced, trains into `LC_DIR/LC_RUN` (which must not exist).
use depthkit::data::synth::{generate, SynthConfig};
use depthkit::data::{diode, DiodeIndex, Domain, ScanOptions};
use depthkit::eval::{evaluate_samples, mean_log_depth};
use depthkit::train::{train, NoProgress, Preset, TrainConfig, TrainOptions, TrainedModel};

fn main() {
    let seed: u64 = std::env::var("LC_SEED").unwrap().parse().unwrap();
    let dir = std::path::PathBuf::from(std::env::var("LC_DIR").unwrap());
    let data = dir.join("data");
    if !data.exists() {
        generate(&SynthConfig {
            out: data.clone(),
            split: "train".into(),
            domains: Domain::ALL.to_vec(),
            scenes: std::env::var("LC_SCENES").map_or(64, |v| v.parse().unwrap()),
            scans_per_scene: 1,
            images_per_scan: 4,
            width: 128,
            height: 96,
            seed,
        })
        .unwrap();
    }
    let mut v = serde_json::to_value(TrainConfig {
        data: data.clone(),
        ..TrainConfig::preset(Preset::Tiny)
    })
    .unwrap();
    if let Ok(o) = std::env::var("LC_CFG") {
        let o: serde_json::Value = serde_json::from_str(&o).unwrap();
        for (k, x) in o.as_object().unwrap() {
            v[k] = x.clone();
        }
    }
    let cfg: TrainConfig = serde_json::from_value(v).unwrap();
    let run_dir = dir.join(std::env::var("LC_RUN").unwrap_or("run".into()));
    let t0 = std::time::Instant::now();
    let s = train(&cfg, &run_dir, &TrainOptions::default(), &mut NoProgress).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    println!("epoch train_loss val_loss val_mae_log val_abs_rel val_delta1 images/s");
    for r in &s.history {
        println!(
            "{} {:.4} {:.4} {:.4} {:.4} {:.4} {:.1}",
            r.epoch,
            r.train_loss,
            r.val_loss,
            r.val_mae_log,
            r.val_abs_rel,
            r.val_delta1,
            r.images_per_s
        );
    }
    let (index, _) =
        DiodeIndex::scan_with(&data, &ScanOptions { seed: cfg.seed, ..Default::default() })
            .unwrap();
    let (train_s, val_s) = diode::split(index.samples(), cfg.val_split, cfg.seed).unwrap();
    let base = mean_log_depth(&train_s, &cfg.preprocess()).unwrap();
    let model = TrainedModel::load(&run_dir).unwrap();
    let e = evaluate_samples(&model, &val_s, base).unwrap();
    // per-image
    let mut rows = Vec::new();
    for smp in &val_s {
        let one = evaluate_samples(&model, std::slice::from_ref(smp), base).unwrap();
        rows.push((one.model.mean.abs_rel, one.baseline.mean.abs_rel, smp.stem.clone()));
    }
    rows.sort_by(|a, b| b.0.total_cmp(&a.0));
    for r in rows.iter().take(5) {
        println!("  worst {} model {:.3} base {:.3}", r.2, r.0, r.1);
    }
    println!(
        "RESULT seed {seed} cfg {} : {secs:.0} s; model AbsRel {:.4} baseline exp({base:.3}) AbsRel {:.4} ratio {:.2}",
        std::env::var("LC_CFG").unwrap_or_default(),
        e.model.mean.abs_rel,
        e.baseline.mean.abs_rel,
        e.baseline.mean.abs_rel / e.model.mean.abs_rel
    );
}
