//! `eval::runner` and `eval::worst` end to end on a synthetic DIODE tree (generated with
//! `data::synth` in a temporary folder, 16 × 12 pixels): predictions derived from the ground
//! truth, the subset split, every error the issue names, the tiny Depth Anything fixture model
//! and the worst-images figure.

mod common;

use std::path::{Path, PathBuf};

use depthkit::data::diode::{self, DiodeIndex, Domain, Sample, ScanOptions};
use depthkit::data::{load_raw, SynthConfig};
use depthkit::eval::runner::{
    self, DepthSource, ModelSource, PredDirSource, Selection, SourceSpec, Subset,
};
use depthkit::eval::{worst, AlignMode, EvalOptions, PredKind};
use depthkit::npy::write_npy_f32;
use depthkit::pipeline::LoadOptions;

const W: usize = 16;
const H: usize = 12;

/// A synthetic DIODE tree under `root/data`: `scenes × 2 scans × 2 views` per domain.
fn synth(root: &Path, domains: &[Domain], scenes: usize) -> PathBuf {
    let data = root.join("data");
    let cfg = SynthConfig {
        out: data.clone(),
        domains: domains.to_vec(),
        scenes,
        scans_per_scene: 2,
        images_per_scan: 2,
        width: W,
        height: H,
        ..SynthConfig::default()
    };
    depthkit::data::generate(&cfg).unwrap();
    data
}

fn all_samples(data: &Path) -> Vec<Sample> {
    runner::select_samples(data, &Selection::default()).unwrap().0
}

/// Writes `<preds>/<stem>.npy` = `f(gt)` per pixel for every sample; `chw` writes `[1, H, W]`
/// for every other sample.
fn write_preds(samples: &[Sample], preds: &Path, chw: bool, f: impl Fn(f32) -> f32) {
    std::fs::create_dir_all(preds).unwrap();
    for (i, s) in samples.iter().enumerate() {
        let raw = load_raw(s).unwrap();
        let values: Vec<f32> = raw.depth.iter().map(|&g| f(g)).collect();
        let shape: Vec<usize> = if chw && i % 2 == 1 {
            vec![1, raw.height, raw.width]
        } else {
            vec![raw.height, raw.width]
        };
        write_npy_f32(&preds.join(format!("{}.npy", s.stem)), &shape, &values).unwrap();
    }
}

fn pred_dir(preds: &Path, kind: PredKind) -> Box<dyn DepthSource> {
    runner::open_source(&SourceSpec::PredDir { dir: preds.to_path_buf(), kind }).unwrap()
}

#[test]
fn perfect_and_aligned_predictions_score_perfectly() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &Domain::ALL, 1);
    let samples = all_samples(&data);
    assert_eq!(samples.len(), 8);
    let opts = EvalOptions::new(&data);

    // The ground truth itself, as depth: auto = none, exactly perfect.
    let perfect = dir.path().join("perfect");
    write_preds(&samples, &perfect, true, |g| g);
    let report = runner::evaluate_source(
        &samples,
        pred_dir(&perfect, PredKind::Depth).as_ref(),
        &opts,
        |_| {},
    )
    .unwrap();
    assert_eq!(report.alignment.as_str(), "none");
    assert_eq!(report.overall.n_images, 8);
    assert_eq!(report.overall.metrics.abs_rel, 0.0);
    assert_eq!(report.overall.metrics.rmse, 0.0);
    assert_eq!(report.overall.metrics.d1, 1.0);
    assert_eq!(report.per_domain["indoors"].n_images, 4);
    assert_eq!(report.per_domain["outdoor"].metrics.d1, 1.0);
    assert_eq!(report.options.pred_dir.as_deref(), Some(perfect.as_path()));
    assert_eq!(report.model, None);

    // 3.7 × depth with median scaling: perfect up to f32 rounding.
    let scaled = dir.path().join("scaled");
    write_preds(&samples, &scaled, true, |g| 3.7 * g);
    let mut median = opts.clone();
    median.align = AlignMode::Median;
    let src = pred_dir(&scaled, PredKind::Depth);
    let r = runner::evaluate_source(&samples, src.as_ref(), &median, |_| {}).unwrap();
    assert_eq!(r.alignment.as_str(), "median");
    assert!(r.overall.metrics.abs_rel < 1e-6, "{}", r.overall.metrics.abs_rel);
    assert_eq!(r.overall.metrics.d1, 1.0);
    // Without alignment the same files are 2.7 too far: AbsRel 2.7 indoors (outdoors the
    // 350 m clamp cuts some errors short).
    let r = runner::evaluate_source(&samples, src.as_ref(), &opts, |_| {}).unwrap();
    let indoors = r.per_domain["indoors"].metrics.abs_rel;
    assert!((indoors - 2.7).abs() < 1e-6, "{indoors}");
    assert!(r.overall.metrics.abs_rel < 2.7 && r.overall.metrics.abs_rel > 2.0);

    // A disparity 2/g + 0.3 (0 where there is no ground truth) with auto = lsq-disparity.
    let disp = dir.path().join("disp");
    write_preds(&samples, &disp, false, |g| if g > 0.0 { 2.0 / g + 0.3 } else { 0.0 });
    let src = pred_dir(&disp, PredKind::Disparity);
    let r = runner::evaluate_source(&samples, src.as_ref(), &opts, |_| {}).unwrap();
    assert_eq!(r.alignment.as_str(), "lsq-disparity");
    assert!(r.overall.metrics.abs_rel < 1e-5, "{}", r.overall.metrics.abs_rel);
    assert_eq!(r.overall.metrics.d1, 1.0);
}

#[test]
fn missing_ambiguous_and_mis_shaped_predictions_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &[Domain::Indoors], 1);
    let samples = all_samples(&data);
    let preds = dir.path().join("preds");
    write_preds(&samples, &preds, false, |g| g);
    let opts = EvalOptions::new(&data);

    // Two missing files: both listed, before any image is scored.
    for s in &samples[1..3] {
        std::fs::remove_file(preds.join(format!("{}.npy", s.stem))).unwrap();
    }
    let mut calls = 0;
    let err = runner::evaluate_source(
        &samples,
        pred_dir(&preds, PredKind::Depth).as_ref(),
        &opts,
        |_| calls += 1,
    )
    .unwrap_err()
    .to_string();
    assert_eq!(calls, 0);
    assert!(err.contains("2 of 4 image(s) have no prediction"), "{err}");
    assert!(err.contains(&samples[1].stem) && err.contains(&samples[2].stem), "{err}");
    assert!(!err.contains(&samples[0].stem), "{err}");

    // A transposed prediction: an error naming the file.
    let s = &samples[1];
    let path = preds.join(format!("{}.npy", s.stem));
    write_npy_f32(&path, &[W, H], &[1.0; W * H]).unwrap();
    write_npy_f32(&preds.join(format!("{}.npy", samples[2].stem)), &[H, W], &[1.0; W * H]).unwrap();
    let err = runner::evaluate_source(
        &samples,
        pred_dir(&preds, PredKind::Depth).as_ref(),
        &opts,
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains(&path.display().to_string()) && err.contains("transposed"), "{err}");

    // A prediction at half the size is resized, not refused.
    write_npy_f32(&path, &[H / 2, W / 2], &[1.0; W * H / 4]).unwrap();
    runner::evaluate_source(&samples, pred_dir(&preds, PredKind::Depth).as_ref(), &opts, |_| {})
        .unwrap();

    // A 3-D array that is not [1, H, W].
    write_npy_f32(&path, &[2, H, W], &[1.0; 2 * W * H]).unwrap();
    let err = runner::evaluate_source(
        &samples,
        pred_dir(&preds, PredKind::Depth).as_ref(),
        &opts,
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("[H, W] or [1, H, W]") && err.contains("[2, 12, 16]"), "{err}");

    // The same stem twice in the tree: ambiguous.
    std::fs::create_dir_all(preds.join("sub")).unwrap();
    std::fs::copy(
        preds.join(format!("{}.npy", samples[0].stem)),
        preds.join(format!("sub/{}.npy", samples[0].stem)),
    )
    .unwrap();
    let err = runner::evaluate_source(
        &samples,
        pred_dir(&preds, PredKind::Depth).as_ref(),
        &opts,
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("several predictions") && err.contains("2 files"), "{err}");
}

#[test]
fn nested_prediction_folders_are_found_by_stem() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &[Domain::Outdoor], 1);
    let samples = all_samples(&data);
    // The layout `depthkit predict --out preds data` writes: the dataset's sub-folders.
    let preds = dir.path().join("preds");
    for s in &samples {
        let rel = s.image.parent().unwrap().strip_prefix(&data).unwrap();
        let raw = load_raw(s).unwrap();
        let out = preds.join(rel).join(format!("{}.npy", s.stem));
        std::fs::create_dir_all(out.parent().unwrap()).unwrap();
        write_npy_f32(&out, &[H, W], &raw.depth).unwrap();
    }
    let src = PredDirSource::open(&preds, PredKind::Depth).unwrap();
    let r = runner::evaluate_source(&samples, &src, &EvalOptions::new(&data), |_| {}).unwrap();
    assert_eq!(r.overall.metrics.abs_rel, 0.0);
}

#[test]
fn empty_datasets_and_selections_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty/val/indoors");
    std::fs::create_dir_all(&empty).unwrap();
    let err = runner::select_samples(&dir.path().join("empty"), &Selection::default()).unwrap_err();
    assert!(err.to_string().contains("empty DIODE dataset"), "{err}");
    let err = runner::select_samples(&dir.path().join("nothing"), &Selection::default());
    assert!(err.is_err());

    let data = synth(dir.path(), &[Domain::Indoors], 1);
    let sel = Selection { domains: vec![Domain::Outdoor], ..Selection::default() };
    let err = runner::select_samples(&data, &sel).unwrap_err().to_string();
    assert!(err.contains("nothing to evaluate") && err.contains("outdoor"), "{err}");
    let sel = Selection { subset: Subset::Val, val_split: 0.0, ..Selection::default() };
    let err = runner::select_samples(&data, &sel).unwrap_err().to_string();
    assert!(err.contains("subset val (val_split 0, seed 42)"), "{err}");
    let sel = Selection { subset: Subset::Val, val_split: 1.5, ..Selection::default() };
    assert!(runner::select_samples(&data, &sel).is_err());

    let src = PredDirSource::open(dir.path(), PredKind::Depth).unwrap();
    let err = runner::evaluate_source(&[], &src, &EvalOptions::new(&data), |_| {}).unwrap_err();
    assert!(err.to_string().contains("nothing to evaluate"), "{err}");
}

#[test]
fn subsets_are_the_seeded_split_of_the_whole_index() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &Domain::ALL, 2); // 16 images
    let stems = |v: &[Sample]| v.iter().map(|s| s.stem.clone()).collect::<Vec<_>>();
    for seed in [42, 7] {
        let pick = |subset, domains: Vec<Domain>| {
            let sel = Selection { subset, domains, val_split: 0.25, seed };
            stems(&runner::select_samples(&data, &sel).unwrap().0)
        };
        // What training does: scan with the seed, split the whole index.
        let opts = ScanOptions { seed, ..ScanOptions::default() };
        let (index, _) = DiodeIndex::scan_with(&data, &opts).unwrap();
        let (train, val) = diode::split(index.samples(), 0.25, seed).unwrap();
        assert_eq!(pick(Subset::Train, vec![]), stems(&train));
        assert_eq!(pick(Subset::Val, vec![]), stems(&val));
        assert_eq!(val.len(), 4);
        assert_eq!(pick(Subset::All, vec![]), stems(index.samples()));
        // The domain filter comes after the split: a subset of the same validation set.
        let val_outdoor = pick(Subset::Val, vec![Domain::Outdoor]);
        let want: Vec<String> =
            val.iter().filter(|s| s.domain == Domain::Outdoor).map(|s| s.stem.clone()).collect();
        assert_eq!(val_outdoor, want);
    }
}

#[test]
fn tiny_depth_anything_runs_with_lsq_disparity() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &[Domain::Indoors], 1);
    let samples = &all_samples(&data)[..1];
    let spec = SourceSpec::Model {
        spec: common::tiny_model("tiny-relative").display().to_string(),
        load: LoadOptions::default(),
        post_process: false,
    };
    let source = runner::open_source(&spec).unwrap();
    assert_eq!(source.kind(), PredKind::Disparity);
    assert_eq!(source.is_metric(), Some(false));
    let report =
        runner::evaluate_source(samples, source.as_ref(), &EvalOptions::new(&data), |_| {})
            .unwrap();
    assert_eq!(report.alignment.as_str(), "lsq-disparity");
    assert_eq!(report.requested_alignment, AlignMode::Auto);
    assert_eq!(
        report.model.as_deref(),
        Some(common::tiny_model("tiny-relative").display().to_string().as_str())
    );
    assert_eq!(report.options.metric_model, Some(false));
    let m = report.overall.metrics;
    assert!(m.abs_rel.is_finite() && m.abs_rel > 0.0 && (0.0..=1.0).contains(&m.d1), "{m:?}");

    // The source is the predict pipeline: values at the image's size.
    let model = depthkit::pipeline::DepthAnything::from_pretrained(
        &common::tiny_model("tiny-relative").display().to_string(),
        &LoadOptions::default(),
    )
    .unwrap();
    let raw = load_raw(&samples[0]).unwrap();
    let want = model.predict(&raw.image).unwrap();
    let src = ModelSource::new(model, "tiny");
    let got = src.predict(&samples[0], &raw.image).unwrap();
    assert_eq!((got.height, got.width), (H, W));
    assert_eq!(got.values, want.data);
}

#[test]
fn worst_figure_ranks_by_abs_rel_and_draws_four_panels_per_row() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &[Domain::Indoors], 1);
    let samples = all_samples(&data);
    let preds = dir.path().join("preds");
    // Image i is predicted (1 + 0.1·i) too far: the last image is the worst.
    std::fs::create_dir_all(&preds).unwrap();
    for (i, s) in samples.iter().enumerate() {
        let raw = load_raw(s).unwrap();
        let v: Vec<f32> = raw.depth.iter().map(|&g| g * (1.0 + 0.1 * i as f32)).collect();
        write_npy_f32(&preds.join(format!("{}.npy", s.stem)), &[H, W], &v).unwrap();
    }
    let src = pred_dir(&preds, PredKind::Depth);
    let report =
        runner::evaluate_source(&samples, src.as_ref(), &EvalOptions::new(&data), |_| {}).unwrap();
    let rows = worst::worst_images(&report, &samples, src.as_ref(), 2).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0].stem, samples[3].stem);
    assert_eq!(rows[1].stem, samples[2].stem);
    assert!((rows[0].abs_rel - 0.3).abs() < 1e-5, "{}", rows[0].abs_rel);
    // The row holds the aligned (here: unaligned, clamped) prediction that was scored.
    let raw = load_raw(&samples[3]).unwrap();
    for ((&p, &g), &v) in rows[0].pred.iter().zip(&raw.depth).zip(&rows[0].valid) {
        if v {
            assert!((p - 1.3 * g).abs() <= 1e-5 * g, "{p} vs {g}");
        }
    }
    let figure = worst::worst_figure(&rows, report.alignment).unwrap();
    assert_eq!(figure.panels.len(), 8);
    assert_eq!(figure.layout().images.len(), 8);
    let path = dir.path().join("out/worst.png");
    let n = worst::write_worst_figure(&report, &samples, src.as_ref(), 10, &path).unwrap();
    assert_eq!(n, 4);
    let img = image::open(&path).unwrap();
    assert!(img.width() > 4 * 256 && img.height() > 4 * 256, "{}x{}", img.width(), img.height());
}

#[test]
fn report_json_has_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), &Domain::ALL, 1);
    let samples = all_samples(&data);
    let preds = dir.path().join("preds");
    write_preds(&samples, &preds, false, |g| g * 1.1);
    let src = pred_dir(&preds, PredKind::Depth);
    let report =
        runner::evaluate_source(&samples, src.as_ref(), &EvalOptions::new(&data), |_| {}).unwrap();
    let path = dir.path().join("report.json");
    report.write_json(&path).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog", "d1", "d2", "d3"];
    for obj in [&v["overall"], &v["per_domain"]["indoors"], &v["per_domain"]["outdoor"]] {
        for k in keys {
            assert!(obj[k].is_f64(), "{k} missing in {obj}");
            assert!(obj["pooled"][k].is_f64(), "pooled.{k} missing");
        }
        assert!(obj["n_images"].is_u64());
        assert_eq!(obj["alignment"], "none");
    }
    assert!((v["overall"]["abs_rel"].as_f64().unwrap() - 0.1).abs() < 1e-5);
    assert_eq!(v["overall"]["n_images"], 8);
    assert_eq!(v["dataset"], data.display().to_string());
    assert_eq!(v["options"]["pred_dir"], preds.display().to_string());
    assert_eq!(v["silog"]["lambda"], 0.5);
    assert_eq!(v["images"].as_array().unwrap().len(), 8);
}
