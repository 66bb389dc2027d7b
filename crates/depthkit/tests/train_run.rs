//! The training loop end to end on a tiny synthetic DIODE set: run folder, resume (straight vs
//! 1 + 1 epochs, and after an interruption mid-epoch), refusal to overwrite, divergence,
//! prediction with the run; and (ignored, minutes) the learning check of the tiny preset.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use candle::{Device, Tensor};
use depthkit::data::synth::{generate, SynthConfig};
use depthkit::data::{diode, DiodeIndex, Domain, ScanOptions};
use depthkit::eval::{evaluate_samples, mean_log_depth};
use depthkit::models::resnet::ResNetDepth;
use depthkit::models::unet::UNetConfig;
use depthkit::models::DepthKind;
use depthkit::train::checkpoint;
use depthkit::train::metrics::CSV_HEADER;
use depthkit::train::optim::LrSchedule;
use depthkit::train::{
    train, NoProgress, Preset, RunInfo, StopReason, TrainConfig, TrainOptions, TrainedModel,
    WhichCheckpoint,
};

/// A synthetic DIODE set of `2 · scenes · 4` samples of `w × h` in `dir/data`.
fn synth(dir: &Path, scenes: usize, w: usize, h: usize) -> PathBuf {
    let out = dir.join("data");
    let cfg = SynthConfig {
        out: out.clone(),
        split: "train".into(),
        domains: Domain::ALL.to_vec(),
        scenes,
        scans_per_scene: 1,
        images_per_scan: 4,
        width: w,
        height: h,
        seed: 7,
    };
    generate(&cfg).unwrap();
    out
}

/// A minuscule configuration: ResNet18, widths / 32, 32², batch 3, 8 samples (6 train, 2 val).
fn tiny_config(data: &Path, epochs: u64) -> TrainConfig {
    TrainConfig {
        data: data.to_path_buf(),
        epochs,
        batch_size: 3,
        img_size: 32,
        val_split: 0.25,
        model: UNetConfig { encoder: ResNetDepth::Resnet18, width_scale: 32 },
        pretrained: "none".into(),
        workers: 1,
        flip: true,
        // A constant rate: the tiny preset's whole-run cosine depends on `epochs`, which the
        // resume test raises from 1 to 2.
        schedule: LrSchedule::Constant,
        ..TrainConfig::preset(Preset::Tiny)
    }
}

fn weights(run_dir: &Path) -> HashMap<String, Tensor> {
    let path = run_dir.join("last/weights.safetensors");
    candle::safetensors::load(path, &Device::Cpu).unwrap()
}

fn assert_identical(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>, what: &str) {
    assert_eq!(a.len(), b.len());
    for (name, ta) in a {
        let va = ta.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let vb = b[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let same = va.iter().zip(&vb).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{what}: {name} differs");
    }
}

#[test]
fn resume_is_exact_and_runs_are_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1, 64, 48);
    let opts = TrainOptions::default();

    // Two epochs in one go.
    let straight = dir.path().join("straight");
    let s = train(&tiny_config(&data, 2), &straight, &opts, &mut NoProgress).unwrap();
    assert_eq!((s.stop, s.epochs_done, s.steps), (StopReason::Finished, 2, 4));
    assert_eq!((s.train_samples, s.val_samples), (6, 2));
    for f in ["run.json", "metrics.csv", "loss.png", "last/state.json", "best/weights.safetensors"]
    {
        assert!(straight.join(f).is_file(), "missing {f}");
    }
    let csv = std::fs::read_to_string(straight.join("metrics.csv")).unwrap();
    assert!(csv.starts_with(CSV_HEADER) && csv.lines().count() == 3, "{csv}");
    assert_eq!(RunInfo::read(&straight).unwrap().config, tiny_config(&data, 2));
    for r in &s.history {
        assert!(r.train_loss.is_finite() && r.val_loss.is_finite() && r.val_abs_rel > 0.0);
        assert!((0.0..=1.0).contains(&r.val_delta1));
    }

    // Interrupted after the first step (as Ctrl-C does), resumed mid-epoch to the end of
    // epoch 1, then resumed again with the number of epochs raised to 2.
    let split = dir.path().join("split");
    let stop = TrainOptions { stop: Some(Arc::new(AtomicBool::new(true))), ..opts.clone() };
    let s1 = train(&tiny_config(&data, 1), &split, &stop, &mut NoProgress).unwrap();
    assert_eq!((s1.stop, s1.epochs_done, s1.steps), (StopReason::Interrupted, 0, 1));
    assert!(!split.join("metrics.csv").exists());
    let resume = TrainOptions { resume: true, ..TrainOptions::default() };
    let s2 = train(&tiny_config(&data, 1), &split, &resume, &mut NoProgress).unwrap();
    assert_eq!((s2.stop, s2.epochs_done, s2.steps), (StopReason::Finished, 1, 2));
    assert_eq!(s.history[0].train_loss, s2.history[0].train_loss);
    let s3 = train(&tiny_config(&data, 2), &split, &resume, &mut NoProgress).unwrap();
    assert_eq!((s3.epochs_done, s3.steps, s3.history.len()), (2, 4, 2));
    assert_identical(&weights(&straight), &weights(&split), "1 (interrupted) + resume 1");
    assert_eq!(s.history[1].train_loss, s3.history[1].train_loss);
    assert_eq!(s.history[1].val_loss, s3.history[1].val_loss);
    assert_eq!(RunInfo::read(&split).unwrap().config.epochs, 2);

    // An existing run is refused without --resume and left untouched.
    let before = std::fs::read(straight.join("last/weights.safetensors")).unwrap();
    let err =
        train(&tiny_config(&data, 2), &straight, &opts, &mut NoProgress).unwrap_err().to_string();
    assert!(err.contains("already exists") && err.contains("--resume"), "{err}");
    assert_eq!(before, std::fs::read(straight.join("last/weights.safetensors")).unwrap());
    // Resuming with another configuration is refused too.
    let other = TrainConfig { seed: 1, ..tiny_config(&data, 2) };
    let err = train(&other, &straight, &resume, &mut NoProgress).unwrap_err().to_string();
    assert!(err.contains("seed"), "{err}");

    // The run predicts metric depth at the image's own size.
    let model = TrainedModel::load(&straight).unwrap();
    let img = image::RgbImage::from_fn(50, 30, |x, y| image::Rgb([x as u8 * 5, y as u8 * 8, 90]));
    let depth = model.predict(&img).unwrap();
    assert_eq!((depth.width, depth.height, depth.kind), (50, 30, DepthKind::Metric));
    assert!(depth.data.iter().all(|v| v.is_finite() && *v > 0.0));
}

#[test]
fn a_diverging_run_stops_with_a_clear_error_and_keeps_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1, 64, 48);
    let run_dir = dir.path().join("run");
    // Epoch 1 (steps 0 and 1) at lr 1e-3; from step 2 on the rate is 1e27, which blows the
    // decoder (no normalisation) up within a step or two.
    let cfg = TrainConfig {
        schedule: LrSchedule::Step { every: 2, gamma: 1e30 },
        ..tiny_config(&data, 5)
    };
    let err =
        train(&cfg, &run_dir, &TrainOptions::default(), &mut NoProgress).unwrap_err().to_string();
    assert!(err.contains("diverged") && err.contains("--lr") && err.contains("last"), "{err}");
    let state = checkpoint::read_state(&run_dir.join("last")).unwrap();
    assert_eq!((state.epoch, state.step), (1, 2));
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
    // The kept checkpoint still loads and predicts finite depth.
    let model = TrainedModel::load_with(&run_dir, WhichCheckpoint::Last, &Device::Cpu).unwrap();
    let img = image::RgbImage::from_pixel(40, 40, image::Rgb([100, 120, 140]));
    assert!(model.predict(&img).unwrap().data.iter().all(|v| v.is_finite()));
}

/// Sets the stop flag when validation starts, as a Ctrl-C then would.
struct StopAtValidation(Arc<AtomicBool>);

impl depthkit::train::Progress for StopAtValidation {
    fn validation_start(&mut self, _batches: usize) {
        self.0.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

#[test]
fn a_stop_during_validation_saves_at_once_and_the_resume_is_still_exact() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1, 64, 48);
    let straight = dir.path().join("straight");
    let s = train(&tiny_config(&data, 1), &straight, &TrainOptions::default(), &mut NoProgress)
        .unwrap();
    let split = dir.path().join("split");
    let flag = Arc::new(AtomicBool::new(false));
    let opts = TrainOptions { stop: Some(flag.clone()), ..TrainOptions::default() };
    let s1 = train(&tiny_config(&data, 1), &split, &opts, &mut StopAtValidation(flag)).unwrap();
    // Both steps done, the epoch not: no metrics row yet, `last` saved mid-epoch.
    assert_eq!((s1.stop, s1.epochs_done, s1.steps), (StopReason::Interrupted, 0, 2));
    assert!(!split.join("metrics.csv").exists());
    assert_eq!(checkpoint::read_state(&split.join("last")).unwrap().epoch, 0);
    let resume = TrainOptions { resume: true, ..TrainOptions::default() };
    let s2 = train(&tiny_config(&data, 1), &split, &resume, &mut NoProgress).unwrap();
    assert_eq!((s2.stop, s2.epochs_done, s2.steps), (StopReason::Finished, 1, 2));
    assert_eq!(s.history[0].train_loss, s2.history[0].train_loss);
    assert_eq!(s.history[0].val_loss, s2.history[0].val_loss);
    assert_identical(&weights(&straight), &weights(&split), "stopped in validation + resume");
}

#[test]
fn resume_needs_a_run_and_the_dataset_it_was_split_from() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1, 64, 48);
    let resume = TrainOptions { resume: true, ..TrainOptions::default() };
    let missing = dir.path().join("missing");
    let err = train(&tiny_config(&data, 1), &missing, &resume, &mut NoProgress).unwrap_err();
    assert!(err.to_string().contains("missing: cannot resume: no such run folder"), "{err}");
    assert!(!missing.exists(), "no new run was started");

    let run = dir.path().join("run");
    train(&tiny_config(&data, 1), &run, &TrainOptions::default(), &mut NoProgress).unwrap();
    let info = RunInfo::read(&run).unwrap();
    assert_eq!(info.config.data, data.canonicalize().unwrap());
    assert!(info.split_hash.as_deref().is_some_and(|h| h.starts_with("fnv1a64:")));
    // One more sample: the same seed would split the set differently.
    let (index, _) = DiodeIndex::scan(&data).unwrap();
    let s = &index.samples()[0];
    let copy = |from: &Path, suffix: &str| {
        std::fs::copy(from, from.with_file_name(format!("{}x{suffix}", s.stem))).unwrap();
    };
    copy(&s.image, ".png");
    copy(&s.depth, "_depth.npy");
    copy(&s.mask, "_depth_mask.npy");
    let err = train(&tiny_config(&data, 2), &run, &resume, &mut NoProgress).unwrap_err();
    let e = err.to_string();
    assert!(e.contains("no longer gives the split") && e.contains("7 train / 2 val"), "{e}");
    assert!(
        matches!(err, depthkit::Error::SplitMismatch { now: (7, 2), recorded: (6, 2), .. }),
        "{err:?}"
    );
    assert_eq!(checkpoint::read_state(&run.join("last")).unwrap().epoch, 1);

    // An edited run.json cannot make prediction allocate an absurd input.
    let path = run.join("run.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["config"]["img_size"] = serde_json::json!(1u64 << 40);
    std::fs::write(&path, v.to_string()).unwrap();
    let e = TrainedModel::load(&run).unwrap_err().to_string();
    assert!(e.contains("run.json") && e.contains("image size"), "{e}");
}

#[test]
fn a_dataset_whose_every_mask_is_empty_is_refused_before_the_first_step() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), 1, 64, 48);
    let (index, _) = DiodeIndex::scan(&data).unwrap();
    for s in index.samples() {
        let m = depthkit::npy::read_npy(&s.mask).unwrap();
        depthkit::npy::write_npy_f32(&s.mask, &m.shape, &vec![0.0; m.data.len()]).unwrap();
    }
    let run = dir.path().join("run");
    let err =
        train(&tiny_config(&data, 1), &run, &TrainOptions::default(), &mut NoProgress).unwrap_err();
    assert!(
        matches!(&err, depthkit::Error::NoUsableSamples { part, usable: 0, total: 6, .. }
            if part == "training"),
        "{err:?}"
    );
    assert!(err.to_string().contains("no usable training samples"), "{err}");
    assert!(!run.exists(), "no run folder for a run that never started");
}

/// The learning check: the tiny preset on a synthetic set beats the mean-log-depth baseline's
/// validation AbsRel by at least 2×. Minutes on two cores:
/// `cargo test --release -p depthkit --test train_run -- --ignored --nocapture`.
#[test]
#[ignore]
fn tiny_preset_learns_synthetic_depth() {
    let dir = tempfile::tempdir().unwrap();
    // The demo's dataset size: 64 scenes per domain, 512 samples of 128×96.
    let data = synth(dir.path(), 64, 128, 96);
    let cfg = TrainConfig { data: data.clone(), ..TrainConfig::preset(Preset::Tiny) };
    let run_dir = dir.path().join("run");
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
    println!(
        "{} train / {} val samples, {secs:.0} s; full-resolution validation AbsRel {:.4} (δ1 {:.3}) vs baseline exp({base:.3}) AbsRel {:.4} (δ1 {:.3})",
        train_s.len(),
        val_s.len(),
        e.model.mean.abs_rel,
        e.model.mean.d1,
        e.baseline.mean.abs_rel,
        e.baseline.mean.d1
    );
    assert!(e.model.mean.abs_rel * 2.0 <= e.baseline.mean.abs_rel, "{e:?}");
}
