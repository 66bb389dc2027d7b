//! The video protocol (one alignment per sequence, TAE) and `synth --sequence`.
//!
//! `tests/fixtures/video/` comes from `scripts/reference/export_video_fixtures.py` (numpy
//! 2.4.6, seed 20260501; its TAE checked against Video Depth Anything's own `tae_torch` at
//! commit 4f5ae231, see `manifest.json`); regenerate with
//! `/work/pyref/bin/python scripts/reference/export_video_fixtures.py --vda-eval-tae FILE`.
//!
//! Tolerance: `1e-6` relative. Both sides fit in f64 and round the aligned depth to f32.

mod common;

use depthkit::data::sequence::{find_sequences, Sequence};
use depthkit::data::synth::{generate_sequences, SequenceConfig};
use depthkit::data::{DiodeIndex, Domain};
use depthkit::eval::runner::PredDirSource;
use depthkit::eval::{evaluate_sequences, EvalOptions, EvalReport, PredKind};
use serde_json::Value;

fn close(what: &str, got: f64, want: f64) {
    assert!((got - want).abs() <= 1e-6 * want.abs() + 1e-12, "{what}: got {got}, want {want}");
}

fn run(seqs: &[Sequence], pred: &std::path::Path, kind: PredKind) -> EvalReport {
    let source = PredDirSource::open(pred, kind).unwrap();
    let opts = EvalOptions::new(pred);
    evaluate_sequences(seqs, &source, &opts, |_| {}).unwrap()
}

#[test]
fn video_protocol_matches_numpy() {
    let dir = common::fixtures("video");
    let expected = common::read_json(&dir.join("expected.json"));
    let seqs = find_sequences(&dir.join("seq")).unwrap();
    assert_eq!(seqs.len(), 1);
    assert_eq!(seqs[0].frames.len(), 6);
    for (name, kind) in [("disparity", PredKind::Disparity), ("exact", PredKind::Depth)] {
        let want = &expected[name];
        let report = run(&seqs, &dir.join(format!("pred_{name}")), kind);
        assert_eq!(report.alignment.as_str(), want["alignment"].as_str().unwrap());
        let video = report.video.as_ref().unwrap();
        let seq = &video.sequences[0];
        close(&format!("{name} scale"), seq.scale, want["scale"].as_f64().unwrap());
        close(&format!("{name} shift"), seq.shift, want["shift"].as_f64().unwrap());
        for (i, img) in report.images.iter().enumerate() {
            assert_eq!((img.scale, img.shift), (seq.scale, seq.shift), "one fit per sequence");
            close(
                &format!("{name} AbsRel {i}"),
                img.metrics.abs_rel,
                want["abs_rel"][i].as_f64().unwrap(),
            );
            close(&format!("{name} d1 {i}"), img.metrics.d1, want["d1"][i].as_f64().unwrap());
        }
        let mean = want["mean_abs_rel"].as_f64().unwrap();
        close(&format!("{name} mean AbsRel"), report.overall.metrics.abs_rel, mean);
        close(&format!("{name} TAE"), seq.tae.unwrap(), want["tae"].as_f64().unwrap());
        close(&format!("{name} mean TAE"), video.tae.unwrap(), want["tae"].as_f64().unwrap());
        let json: Value = serde_json::from_str(&report.to_json().unwrap()).unwrap();
        assert!(json["video"]["sequences"][0]["tae"].is_number());
        assert!(report.format_table().contains("TAE"));
    }
    // The exact depth sits at the benchmark's floor (rounding to whole pixels); per-frame
    // scale errors of ±8 % are twenty times that.
    let tae = |name: &str| expected[name]["tae"].as_f64().unwrap();
    assert!(tae("exact") < 1.0 && tae("disparity") > 20.0 * tae("exact"));
}

#[test]
fn synth_sequences_have_exact_geometry() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("seqs");
    let cfg = SequenceConfig {
        out: out.clone(),
        split: "val".into(),
        domains: vec![Domain::Indoors],
        scenes: 1,
        sequences_per_scene: 1,
        frames: 6,
        width: 48,
        height: 36,
        seed: 3,
    };
    let report = generate_sequences(&cfg).unwrap();
    assert_eq!((report.sequences, report.frames), (1, 6));
    // The DIODE index reads the frames; the sequence file names them in order.
    let (index, _) = DiodeIndex::scan(&out).unwrap();
    assert_eq!(index.len(), 6);
    let seqs = find_sequences(&out).unwrap();
    assert_eq!(seqs[0].name, "val/indoors/scene_00000/seq_00000");
    let stems: Vec<&str> = seqs[0].frames.iter().map(|f| f.sample.stem.as_str()).collect();
    assert_eq!(stems[0], "00000_00000_indoors_0000");
    assert!(stems.windows(2).all(|w| w[0] < w[1]));

    // Exact depth as the prediction: TAE at the rounding floor; a per-frame scale error of
    // ±10 % (what independent relative predictions do) lifts it far above.
    let exact = tmp.path().join("exact");
    let jitter = tmp.path().join("jitter");
    for dir in [&exact, &jitter] {
        std::fs::create_dir_all(dir).unwrap();
    }
    for (i, f) in seqs[0].frames.iter().enumerate() {
        let gt = depthkit::npy::read_npy(&f.sample.depth).unwrap();
        let m = depthkit::npy::read_npy(&f.sample.mask).unwrap();
        let (h, w) = (gt.shape[0], gt.shape[1]);
        let fill = |s: f32| -> Vec<f32> {
            gt.data.iter().zip(&m.data).map(|(&d, &v)| if v > 0.0 { d * s } else { 3.0 }).collect()
        };
        let name = format!("{}.npy", f.sample.stem);
        depthkit::npy::write_npy_f32(&exact.join(&name), &[h, w], &fill(1.0)).unwrap();
        let s = if i % 2 == 0 { 1.1 } else { 0.9 };
        depthkit::npy::write_npy_f32(&jitter.join(&name), &[h, w], &fill(s)).unwrap();
    }
    let exact_tae = run(&seqs, &exact, PredKind::Depth).video.unwrap().tae.unwrap();
    let jitter_tae = run(&seqs, &jitter, PredKind::Depth).video.unwrap().tae.unwrap();
    assert!(exact_tae < 1.0, "exact depth: TAE {exact_tae}");
    assert!(jitter_tae > 10.0 * exact_tae.max(0.1), "TAE {jitter_tae} vs exact {exact_tae}");

    // Generating into a folder that is not empty is refused.
    assert!(generate_sequences(&cfg).unwrap_err().to_string().contains("not empty"));
}

#[test]
fn bad_sequence_files_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("sequence.json");
    let src = std::fs::read_to_string(common::fixtures("video").join("seq/sequence.json")).unwrap();
    let mut v: Value = serde_json::from_str(&src).unwrap();
    v["frames"][2]["camera_to_world"][0][0] = Value::from(3.0);
    std::fs::write(&file, v.to_string()).unwrap();
    let err = Sequence::open(&file).unwrap_err().to_string();
    assert!(err.contains("frame 2") && err.contains("orthonormal"), "{err}");
    std::fs::write(&file, "{\"format\": 1}").unwrap();
    let err = Sequence::open(&file).unwrap_err().to_string();
    assert!(err.contains("sequence.json") && err.contains("not a depthkit sequence"), "{err}");
    v["pose"] = Value::from("world_to_camera");
    v["frames"][2]["camera_to_world"][0][0] = Value::from(1.0);
    std::fs::write(&file, v.to_string()).unwrap();
    assert!(Sequence::open(&file).unwrap_err().to_string().contains("camera_to_world"));
}
