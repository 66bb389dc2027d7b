//! The evaluation core against an independent numpy implementation.
//!
//! The fixtures in `tests/fixtures/eval/` come from
//! `scripts/reference/export_eval_fixtures.py` (numpy 2.4.6, seeds 20240611 and 7; see
//! `manifest.json`); regenerate them with
//! `/work/pyref/bin/python scripts/reference/export_eval_fixtures.py`.
//!
//! Tolerance for numpy comparisons: `|got − want| ≤ 1e-6·|want| + 1e-12`. Both sides compute in
//! f64 from the same f32 inputs; aligned depths are rounded to f32 on both sides, so a depth may
//! differ by one f32 ulp (6e-8 relative).

mod common;

use depthkit::eval::{
    align, compute_metrics, evaluate, resize_bilinear, AlignMode, Alignment, DepthMetrics,
    DepthRange, EvalOptions, EvalReport, EvalSample, MetricAccumulator, PixelSums, PredKind,
};
use depthkit::npy::read_npy;
use serde_json::Value;

const REL: f64 = 1e-6;
const ABS: f64 = 1e-12;

fn load_json(name: &str) -> Value {
    common::read_json(&common::fixtures("eval").join(name))
}

fn load(name: &Value) -> Vec<f32> {
    read_npy(&common::fixtures("eval").join(name.as_str().unwrap())).unwrap().data
}

fn mask(name: &Value) -> Vec<bool> {
    load(name).iter().map(|&m| m > 0.0).collect()
}

fn range(v: &Value) -> DepthRange {
    DepthRange::new(v["min"].as_f64().unwrap() as f32, v["max"].as_f64().unwrap() as f32).unwrap()
}

fn kind(v: &Value) -> PredKind {
    serde_json::from_value(v.clone()).unwrap()
}

fn alignment(v: &str) -> Alignment {
    serde_json::from_value(Value::String(v.into())).unwrap()
}

/// Relative error with the absolute floor folded in; asserts it is within tolerance.
fn check(what: &str, got: f64, want: f64) -> f64 {
    let err = (got - want).abs();
    assert!(err <= REL * want.abs() + ABS, "{what}: got {got}, want {want} (error {err:e})");
    err / want.abs().max(1e-300)
}

/// Compares metrics with the expected JSON object (or null); returns the largest relative error.
fn check_metrics(what: &str, got: Option<DepthMetrics>, want: &Value) -> f64 {
    match (got, want.is_null()) {
        (None, true) => 0.0,
        (Some(m), false) => DepthMetrics::KEYS
            .iter()
            .map(|k| check(&format!("{what}.{k}"), m.get(k).unwrap(), want[k].as_f64().unwrap()))
            .fold(0.0, f64::max),
        (got, _) => panic!("{what}: got {got:?}, want {want}"),
    }
}

struct Case {
    name: String,
    kind: PredKind,
    range: DepthRange,
    gt: Vec<f32>,
    mask: Vec<bool>,
    pred: Vec<f32>,
    json: Value,
}

fn cases() -> Vec<Case> {
    let doc = load_json("cases.json");
    doc["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            kind: kind(&c["kind"]),
            range: range(&c["range"]),
            gt: load(&c["gt"]),
            mask: mask(&c["mask"]),
            pred: load(&c["pred"]),
            json: c.clone(),
        })
        .collect()
}

#[test]
fn metrics_and_alignments_match_numpy() {
    let mut worst_metric = 0.0f64;
    let mut worst_depth = 0.0f64;
    let mut worst_fit = 0.0f64;
    let cases = cases();
    assert_eq!(cases.len(), 8);
    for c in &cases {
        let n_valid = PixelSums::from_pixels(&c.pred, &c.gt, &c.mask, c.range).n;
        assert_eq!(n_valid, c.json["n_valid"].as_u64().unwrap(), "{}", c.name);
        let raw = compute_metrics(&c.pred, &c.gt, &c.mask, c.range);
        worst_metric = worst_metric.max(check_metrics(&c.name, raw, &c.json["raw_metrics"]));

        let aligned_all = load(&c.json["aligned"]);
        let order = c.json["aligned_order"].as_array().unwrap();
        let n = c.gt.len();
        for (i, a) in order.iter().enumerate() {
            let a = a.as_str().unwrap();
            let want = &c.json["alignments"][a];
            let what = format!("{}/{a}", c.name);
            let got = align(&c.pred, &c.gt, &c.mask, alignment(a), c.kind, c.range).unwrap();
            worst_fit = worst_fit
                .max(check(&format!("{what}.scale"), got.scale, want["scale"].as_f64().unwrap()))
                .max(check(&format!("{what}.shift"), got.shift, want["shift"].as_f64().unwrap()));
            let expected = &aligned_all[i * n..(i + 1) * n];
            for (j, (&d, &e)) in got.depth.iter().zip(expected).enumerate() {
                assert!(d.is_finite() && d >= c.range.min() && d <= c.range.max(), "{what}[{j}]");
                let err = check(&format!("{what}.depth[{j}]"), f64::from(d), f64::from(e));
                worst_depth = worst_depth.max(err);
            }
            let m = compute_metrics(&got.depth, &c.gt, &c.mask, c.range);
            worst_metric = worst_metric.max(check_metrics(&what, m, &want["metrics"]));
        }
    }
    eprintln!(
        "max relative error vs numpy: metrics {worst_metric:e}, aligned depth {worst_depth:e}, \
         scale/shift {worst_fit:e}"
    );
}

#[test]
fn degenerate_cases_are_finite_and_documented() {
    let cases = cases();
    let get = |name: &str| cases.iter().find(|c| c.name == name).unwrap();

    let none = get("no_valid");
    assert!(compute_metrics(&none.pred, &none.gt, &none.mask, none.range).is_none());
    for a in [Alignment::Median, Alignment::LsqDepth, Alignment::LsqDisparity] {
        let got = align(&none.pred, &none.gt, &none.mask, a, none.kind, none.range).unwrap();
        assert_eq!((got.scale, got.shift), (1.0, 0.0), "{a}: identity without fit pixels");
    }

    for name in ["constant", "constant_disparity", "single_pixel"] {
        let c = get(name);
        for a in [Alignment::LsqDepth, Alignment::LsqDisparity] {
            let got = align(&c.pred, &c.gt, &c.mask, a, c.kind, c.range).unwrap();
            assert_eq!(got.scale, 0.0, "{name}/{a}: a degenerate fit has scale 0");
            // The output is the best constant: the same depth everywhere.
            assert!(got.depth.iter().all(|&d| d == got.depth[0]), "{name}/{a}");
        }
    }

    // A single valid pixel is matched exactly by every fitted alignment.
    let one = get("single_pixel");
    for a in [Alignment::Median, Alignment::LsqDepth, Alignment::LsqDisparity] {
        let got = align(&one.pred, &one.gt, &one.mask, a, one.kind, one.range).unwrap();
        let m = compute_metrics(&got.depth, &one.gt, &one.mask, one.range).unwrap();
        assert!(m.abs_rel < 1e-6 && m.d1 == 1.0, "{a}: {m:?}");
    }
}

#[test]
fn accumulator_matches_numpy() {
    let doc = load_json("cases.json");
    let cases = cases();
    let mut acc = MetricAccumulator::new();
    for e in doc["accumulator"]["entries"].as_array().unwrap() {
        let c = cases.iter().find(|c| c.name == e["case"].as_str().unwrap()).unwrap();
        let a = alignment(e["alignment"].as_str().unwrap());
        let aligned = align(&c.pred, &c.gt, &c.mask, a, c.kind, c.range).unwrap();
        acc.add(&aligned.depth, &c.gt, &c.mask, c.range);
    }
    let want = &doc["accumulator"]["expected"];
    let got = acc.finish().unwrap();
    assert_eq!(got.n_images as u64, want["n_images"].as_u64().unwrap());
    assert_eq!(got.n_pixels, want["n_pixels"].as_u64().unwrap());
    let e1 = check_metrics("mean", Some(got.mean), &want["mean"]);
    let e2 = check_metrics("pooled", Some(got.pooled), &want["pooled"]);
    eprintln!("accumulator max relative error: mean {e1:e}, pooled {e2:e}");
}

#[test]
fn resize_matches_numpy() {
    let doc = load_json("cases.json");
    let mut worst = 0.0f64;
    for r in doc["resize"].as_array().unwrap() {
        let dims = |v: &Value| (v[0].as_u64().unwrap() as usize, v[1].as_u64().unwrap() as usize);
        let ((h, w), (oh, ow)) = (dims(&r["in"]), dims(&r["out"]));
        let floats = |v: &Value| -> Vec<f64> {
            v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
        };
        let src: Vec<f32> = floats(&r["src"]).iter().map(|&x| x as f32).collect();
        let got = resize_bilinear(&src, h, w, oh, ow).unwrap();
        let want = floats(&r["expected"]);
        assert_eq!(got.len(), want.len());
        for (g, e) in got.iter().zip(&want) {
            // Values are O(1) and may be near 0: compare absolutely, at f32 resolution.
            let err = (f64::from(*g) - e).abs();
            assert!(err <= 1e-6, "{h}×{w} → {oh}×{ow}: got {g}, want {e}");
            worst = worst.max(err);
        }
    }
    eprintln!("resize max absolute error vs numpy: {worst:e}");
}

fn evaluate_fixture() -> (Value, Vec<EvalSample>, EvalOptions) {
    let doc = load_json("evaluate.json");
    let samples = doc["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let u = |k: &str| s[k].as_u64().unwrap() as usize;
            EvalSample {
                stem: s["stem"].as_str().unwrap().into(),
                domain: s["domain"].as_str().unwrap().into(),
                gt: load(&s["gt"]),
                valid_mask: mask(&s["mask"]),
                height: u("height"),
                width: u("width"),
                pred: load(&s["pred"]),
                pred_height: u("pred_height"),
                pred_width: u("pred_width"),
            }
        })
        .collect();
    let mut opts = EvalOptions::new("/data/diode/val");
    opts.range = range(&doc["range"]);
    opts.align = serde_json::from_value(doc["requested_alignment"].clone()).unwrap();
    opts.pred_kind = kind(&doc["pred_kind"]);
    opts.metric_model = doc["metric_model"].as_bool();
    opts.model = Some("depth-anything/Depth-Anything-V2-Small-hf".into());
    (doc, samples, opts)
}

#[test]
fn evaluate_matches_numpy() {
    let (doc, samples, opts) = evaluate_fixture();
    let n = samples.len();
    let mut done = 0;
    let report = evaluate(samples.into_iter().map(Ok), &opts, |k| done = k).unwrap();
    assert_eq!(done, n);
    assert_eq!(report.alignment.as_str(), doc["alignment"].as_str().unwrap());
    let skipped: Vec<&str> = report.skipped.iter().map(|s| s.stem.as_str()).collect();
    let want_skipped: Vec<&str> =
        doc["skipped"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert_eq!(skipped, want_skipped);

    let mut worst = 0.0f64;
    let want = &doc["overall"];
    assert_eq!(report.overall.n_images as u64, want["n_images"].as_u64().unwrap());
    assert_eq!(report.overall.n_pixels, want["n_pixels"].as_u64().unwrap());
    worst = worst.max(check_metrics("overall", Some(report.overall.metrics), &want["mean"]));
    worst =
        worst.max(check_metrics("overall.pooled", Some(report.overall.pooled), &want["pooled"]));
    let domains = doc["per_domain"].as_object().unwrap();
    assert_eq!(report.per_domain.len(), domains.len());
    for (d, want) in domains {
        let got = &report.per_domain[d];
        assert_eq!(got.n_images as u64, want["n_images"].as_u64().unwrap(), "{d}");
        worst = worst.max(check_metrics(d, Some(got.metrics), &want["mean"]));
        worst = worst.max(check_metrics(d, Some(got.pooled), &want["pooled"]));
    }
    let rows = doc["images"].as_array().unwrap();
    assert_eq!(report.images.len(), rows.len());
    for (got, want) in report.images.iter().zip(rows) {
        assert_eq!(got.stem, want["stem"].as_str().unwrap());
        assert_eq!(got.n_pixels, want["n_pixels"].as_u64().unwrap());
        check(&got.stem, got.scale, want["scale"].as_f64().unwrap());
        check(&got.stem, got.shift, want["shift"].as_f64().unwrap());
        worst = worst.max(check_metrics(&got.stem, Some(got.metrics), &want["metrics"]));
    }
    eprintln!("evaluate max relative error vs numpy: {worst:e}");
}

/// Metrics of `pred` after alignment.
fn aligned_metrics(c: &Case, pred: &[f32], a: Alignment, kind: PredKind) -> DepthMetrics {
    let got = align(pred, &c.gt, &c.mask, a, kind, c.range).unwrap();
    compute_metrics(&got.depth, &c.gt, &c.mask, c.range).unwrap()
}

/// Largest relative difference between two metric sets.
fn max_rel(a: &DepthMetrics, b: &DepthMetrics) -> f64 {
    a.values()
        .iter()
        .zip(b.values())
        .map(|(x, y)| (x - y).abs() / y.abs().max(1e-12))
        .fold(0.0, f64::max)
}

#[test]
fn alignment_invariances() {
    // Transformed predictions are rounded to f32 again (6e-8 relative), which moves the metrics
    // by about that much; 1e-5 leaves room for it and nothing else. The shifts b are kept of the
    // order of a·p: a shift that dwarfs a·p (say a = 1e-3, b = 0.8) rounds away the prediction's
    // low bits in f32 itself, and no alignment can recover them (that gave 1.3e-4).
    const TOL: f64 = 1e-5;
    let cases = cases();
    let get = |name: &str| cases.iter().find(|c| c.name == name).unwrap();
    let mut worst = 0.0f64;
    let affine = [(0.37f32, 0.0f32), (4.2, -0.1), (1e-3, 2e-3), (0.5, 0.8), (25.0, 3.0)];

    // lsq-disparity: p and a·p + b (a > 0) give the same metrics, for disparity predictions.
    let c = get("rel_disparity");
    let base = aligned_metrics(c, &c.pred, Alignment::LsqDisparity, PredKind::Disparity);
    for (a, b) in affine {
        let p: Vec<f32> = c.pred.iter().map(|&p| a * p + b).collect();
        let m = aligned_metrics(c, &p, Alignment::LsqDisparity, PredKind::Disparity);
        let e = max_rel(&m, &base);
        assert!(e <= TOL, "lsq-disparity, a={a}, b={b}: {e:e}\n{m:?}\n{base:?}");
        worst = worst.max(e);
    }

    // lsq-depth: the same in depth space.
    let c = get("rel_depth");
    let base = aligned_metrics(c, &c.pred, Alignment::LsqDepth, PredKind::Depth);
    for (a, b) in affine {
        let p: Vec<f32> = c.pred.iter().map(|&p| a * p + b).collect();
        let e = max_rel(&aligned_metrics(c, &p, Alignment::LsqDepth, PredKind::Depth), &base);
        assert!(e <= TOL, "lsq-depth, a={a}, b={b}: {e:e}");
        worst = worst.max(e);
    }

    // median: p and a·p, for depth and for disparity predictions.
    for (name, kind) in [("metric", PredKind::Depth), ("rel_disparity", PredKind::Disparity)] {
        let c = get(name);
        let base = aligned_metrics(c, &c.pred, Alignment::Median, kind);
        for (a, _) in affine {
            let p: Vec<f32> = c.pred.iter().map(|&p| a * p).collect();
            let e = max_rel(&aligned_metrics(c, &p, Alignment::Median, kind), &base);
            assert!(e <= TOL, "median {name}, a={a}: {e:e}");
            worst = worst.max(e);
        }
    }
    eprintln!("alignment invariance: max relative metric change {worst:e}");

    // And the alignments do change the numbers when they should not be invariant: median
    // scaling is not shift-invariant.
    let c = get("rel_depth");
    let base = aligned_metrics(c, &c.pred, Alignment::Median, PredKind::Depth);
    let p: Vec<f32> = c.pred.iter().map(|&p| p + 5.0).collect();
    assert!(max_rel(&aligned_metrics(c, &p, Alignment::Median, PredKind::Depth), &base) > 1e-3);
}

#[test]
fn report_json_has_the_documented_keys() {
    let (_, samples, opts) = evaluate_fixture();
    let report = evaluate(samples.into_iter().map(Ok), &opts, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("report.json");
    report.write_json(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();

    let keys = DepthMetrics::KEYS;
    assert_eq!(keys, ["abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog", "d1", "d2", "d3"]);
    let mut summaries = vec![("overall".to_string(), &v["overall"])];
    for (d, s) in v["per_domain"].as_object().unwrap() {
        summaries.push((format!("per_domain.{d}"), s));
    }
    assert_eq!(summaries.len(), 3, "overall, indoors, outdoor");
    for (name, s) in summaries {
        for k in keys {
            assert!(s[k].is_f64(), "{name}.{k}");
            assert!(s["pooled"][k].is_f64(), "{name}.pooled.{k}");
        }
        assert!(s["n_images"].is_u64(), "{name}.n_images");
        assert!(s["n_pixels"].is_u64(), "{name}.n_pixels");
        assert_eq!(s["alignment"], "lsq-disparity", "{name}.alignment");
    }
    assert_eq!(v["model"], "depth-anything/Depth-Anything-V2-Small-hf");
    assert_eq!(v["dataset"], "/data/diode/val");
    assert_eq!(v["alignment"], "lsq-disparity");
    assert_eq!(v["requested_alignment"], "auto");
    assert_eq!(v["pred_kind"], "disparity");
    assert_eq!(v["range"]["min"].as_f64().unwrap() as f32, 0.6);
    assert_eq!(v["range"]["max"], 350.0);
    assert_eq!(v["silog"]["lambda"], 0.5);
    assert_eq!(v["silog"]["times_100"], false);
    assert_eq!(v["options"]["align"], "auto");
    assert_eq!(v["options"]["subset"], "all");
    let row = &v["images"][0];
    for k in ["stem", "domain", "n_pixels", "scale", "shift"] {
        assert!(!row[k].is_null(), "images[0].{k}");
    }
    for k in keys {
        assert!(row["metrics"][k].is_f64(), "images[0].metrics.{k}");
    }
    assert!(v["skipped"][0]["reason"].is_string());

    // The JSON reads back into the same report (serde_json's default float parser may be off
    // by one ulp, hence the approximate comparison of the numbers).
    let back: EvalReport = serde_json::from_str(&text).unwrap();
    assert_eq!(back.options, report.options);
    assert_eq!((back.alignment, back.skipped.len()), (report.alignment, report.skipped.len()));
    assert_eq!(
        back.per_domain.keys().collect::<Vec<_>>(),
        report.per_domain.keys().collect::<Vec<_>>()
    );
    for (a, b) in back.overall.metrics.values().iter().zip(report.overall.metrics.values()) {
        assert!((a - b).abs() <= 1e-15 * b.abs(), "{a} vs {b}");
    }
    for (a, b) in back.images.iter().zip(&report.images) {
        assert_eq!((&a.stem, &a.domain, a.n_pixels), (&b.stem, &b.domain, b.n_pixels));
    }

    let table = report.format_table();
    for needle in ["lsq-disparity (requested auto)", "mean over images", "pixel-pooled", "indoors"]
    {
        assert!(table.contains(needle), "{needle} missing from\n{table}");
    }
    eprintln!("{table}");
}

#[test]
fn auto_alignment_is_reported() {
    let (_, samples, mut opts) = evaluate_fixture();
    // A metric model's depth is scored without alignment.
    opts.metric_model = Some(true);
    opts.pred_kind = PredKind::Depth;
    let r = evaluate(samples.clone().into_iter().map(Ok), &opts, |_| {}).unwrap();
    assert_eq!(r.alignment, Alignment::None);
    assert_eq!(r.overall.alignment, Alignment::None);
    // An explicit alignment is used as given.
    opts.align = AlignMode::Median;
    let r = evaluate(samples.into_iter().map(Ok), &opts, |_| {}).unwrap();
    assert_eq!(r.alignment, Alignment::Median);
    assert_eq!(r.requested_alignment, AlignMode::Median);
}
