//! End-to-end tests of `depthkit train`, `depthkit predict --model RUN_DIR` and `depthkit demo`
//! on minuscule synthetic data.

#[macro_use]
mod common;

use common::{depthkit, stderr, tiny_dataset, TINY};

use std::path::Path;
use std::process::Command;

#[test]
fn train_resume_refuse_and_predict_with_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    let train = |extra: &[&str]| {
        let mut a: Vec<std::ffi::OsString> =
            vec!["train".into(), "--out".into(), run.clone().into()];
        a.extend(extra.iter().map(|s| s.into()));
        Command::new(env!("CARGO_BIN_EXE_depthkit"))
            .args(&a)
            .env("HF_HUB_OFFLINE", "1")
            .output()
            .unwrap()
    };
    let data_s = data.to_str().unwrap();
    let mut flags = vec!["--data", data_s, "--epochs", "1"];
    flags.extend(TINY);
    let o = train(&flags);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("epoch   1: train loss"), "{}", stderr(&o));
    let cfg = common::assert_run_files(&run);
    assert_eq!(cfg["config"]["img_size"], 32);
    assert_eq!(cfg["config"]["model"]["encoder"], "resnet18");
    assert_eq!(cfg["config"]["pretrained"], "none");

    // An existing run is never overwritten.
    let o = train(&flags);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    // --resume takes the configuration from run.json; only --epochs may change.
    let o = train(&["--resume", "--lr", "0.1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--lr"), "{}", stderr(&o));
    let o = train(&["--resume", "--epochs", "2", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");

    // predict --model RUN_DIR: metric depth at the image's size, the tutorial's figure.
    let image = dir.path().join("photo.png");
    image::RgbImage::from_fn(70, 45, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 128]))
        .save(&image)
        .unwrap();
    let out = dir.path().join("pred");
    let o = depthkit(args![
        "predict",
        "--model",
        run,
        "--out",
        out,
        "--side-by-side",
        "--quiet",
        image
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let npy = depthkit::npy::read_npy(&out.join("photo.npy")).unwrap();
    assert_eq!(npy.shape, vec![45, 70]);
    assert!(npy.data.iter().all(|v| v.is_finite() && *v > 0.0));
    let side = image::open(out.join("photo_side.png")).unwrap();
    assert!(side.width() > 2 * 192, "two panels: {}", side.width());
    assert!(out.join("photo.png").is_file());

    // eval --model RUN_DIR scores the run's own validation split, metric, no alignment.
    let report = dir.path().join("report.json");
    let o = depthkit(args![
        "eval", "--data", data, "--model", run, "--subset", "val", "--report", report, "--quiet"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(v["alignment"], "none", "{v}");
    assert!(v["overall"]["n_images"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["overall"]["abs_rel"].as_f64().unwrap().is_finite(), "{v}");
}

#[test]
fn demo_runs_end_to_end_on_a_minimal_set() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = depthkit(args!["demo", "--out", out, "--scenes", "1", "--epochs", "1", "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "summary.md",
        "evaluation.json",
        "prediction.png",
        "prediction.npy",
        "run/metrics.csv",
        "run/loss.png",
        "run/best/weights.safetensors",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let samples = std::fs::read_dir(out.join("samples")).unwrap().count();
    assert_eq!(samples, 3);
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(summary.contains("baseline") && summary.contains("AbsRel"), "{summary}");
    // A second demo into the same folder is refused.
    let o = depthkit(args!["demo", "--out", out, "--quiet"]);
    assert_eq!(o.status.code(), Some(2));
}

/// `depthkit train ARGS` as a command, in `cwd`, offline.
fn train_cmd(cwd: &Path, args: &[&std::ffi::OsStr]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_depthkit"));
    c.current_dir(cwd).arg("train").args(args).env("HF_HUB_OFFLINE", "1");
    c
}

/// The entries of `dir` whose names contain `.tmp-` or end in `.old` (leftovers of saves).
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-") || n.ends_with(".old"))
        .collect()
}

/// Completed epochs of the run's `last/` checkpoint.
fn last_epoch(run: &Path) -> u64 {
    let text = std::fs::read_to_string(run.join("last/state.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["epoch"].as_u64().unwrap()
}

#[test]
fn preset_then_config_file_then_flags_and_run_json_records_what_was_used() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    // The file sets the size, the flags the epochs; everything else is the tiny preset's (the
    // tutorial's would ask the offline hub for ImageNet weights and fail).
    let cfg = dir.path().join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"epochs": 5, "img_size": 32, "batch_size": 3, "model": {"width_scale": 32}, "workers": 1}"#,
    )
    .unwrap();
    let run = dir.path().join("run");
    let o = train_cmd(
        dir.path(),
        args![
            "--data", data, "--out", run, "--preset", "tiny", "--config", cfg, "--epochs", "1",
            "--quiet"
        ],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let c = &common::run_json(&run)["config"];
    assert_eq!(c["preset"], "tiny", "{c}");
    assert_eq!(c["model"]["encoder"], "resnet18", "{c}");
    assert_eq!(c["model"]["width_scale"], 32, "{c}");
    assert_eq!(c["pretrained"], "none", "{c}");
    assert_eq!(c["flip"], true, "{c}");
    assert_eq!(c["schedule"]["kind"], "cosine", "{c}");
    assert_eq!((c["img_size"].as_u64(), c["epochs"].as_u64()), (Some(32), Some(1)), "{c}");

    // The file's own "preset" applies when the command line names none.
    std::fs::write(
        &cfg,
        r#"{"preset": "tiny", "epochs": 1, "img_size": 32, "batch_size": 3, "model": {"width_scale": 32}, "workers": 1}"#,
    )
    .unwrap();
    let run2 = dir.path().join("run2");
    let o = train_cmd(dir.path(), args!["--data", data, "--out", run2, "--config", cfg, "--quiet"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let c = &common::run_json(&run2)["config"];
    assert_eq!(
        (c["preset"].as_str(), c["model"]["encoder"].as_str()),
        (Some("tiny"), Some("resnet18"))
    );
}

#[test]
fn bad_configurations_and_sizes_are_refused_before_any_work_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("no-data-needed");
    let file = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let alpha =
        file("alpha.json", r#"{"schedule": {"kind": "cosine", "decay_steps": 0, "alpha": -1}}"#);
    let array = file("array.json", "[]");
    let unknown = file("unknown.json", r#"{"epoch": 3}"#);
    let nested = file("nested.json", r#"{"adam": {"learning_rate": 0.1}}"#);
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--config", &alpha], "schedule.alpha"),
        (vec!["--config", &array], "must be a JSON object"),
        (vec!["--config", &unknown], "\"epoch\""),
        (vec!["--config", &nested], "\"adam.learning_rate\""),
        (vec!["--batch-size", "100000", "--img-size", "100000"], "image size"),
        (vec!["--batch-size", "100000", "--img-size", "4096"], "GiB"),
        (vec!["--lr=-0.1"], "learning rate"),
        (vec!["--epochs", "0"], "epochs"),
        (vec!["--val-split", "1.5"], "validation split"),
        (vec!["--workers", "100000000"], "workers"),
        (vec!["--width-scale", "0"], "width_scale"),
    ];
    for (extra, want) in cases {
        let run = dir.path().join("run");
        let mut a: Vec<std::ffi::OsString> =
            vec!["--data".into(), data.clone().into(), "--out".into(), run.clone().into()];
        a.extend(extra.iter().map(|s| s.into()));
        let o = train_cmd(dir.path(), &a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>())
            .output()
            .unwrap();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(want), "{extra:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{extra:?}: one line: {err}");
        assert!(!run.exists(), "{extra:?}: the run folder was created");
    }
}

#[test]
fn a_dataset_without_a_usable_sample_is_refused_before_the_first_step() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    // Every mask empty: every sample would be skipped.
    let mut masks = 0;
    for entry in walk(&data) {
        if entry.to_string_lossy().ends_with("_depth_mask.npy") {
            let m = depthkit::npy::read_npy(&entry).unwrap();
            depthkit::npy::write_npy_f32(&entry, &m.shape, &vec![0.0; m.data.len()]).unwrap();
            masks += 1;
        }
    }
    assert_eq!(masks, 8);
    let run = dir.path().join("run");
    let o = train_cmd(dir.path(), args!["--data", data, "--out", run, "--epochs", "1"])
        .args(TINY)
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no usable training samples") && err.contains("mask"), "{err}");
    assert!(!err.contains("diverged") && !err.contains("epoch   1"), "{err}");
    assert!(!run.exists(), "nothing was trained, no run folder");
}

/// Every file below `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn resume_names_a_missing_run_reads_canonical_paths_takes_data_and_checks_the_split() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    tiny_dataset(root);
    // --resume of a folder that does not exist is an error, not a new run.
    let o =
        train_cmd(root, args!["--out", "nowhere", "--resume", "--data", "data"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("nowhere") && stderr(&o).contains("no such run"), "{}", stderr(&o));
    assert!(!root.join("nowhere").exists());

    // A relative --data is stored canonical: the run resumes from another directory (with
    // another number of loader threads, which --resume accepts).
    let o = train_cmd(root, args!["--data", "data", "--out", "run", "--epochs", "1"])
        .args(TINY)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let recorded =
        common::run_json(&root.join("run"))["config"]["data"].as_str().unwrap().to_string();
    assert_eq!(Path::new(&recorded), root.join("data").canonicalize().unwrap());
    assert!(common::run_json(&root.join("run"))["split_hash"].is_string());
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir(&elsewhere).unwrap();
    let o = train_cmd(
        &elsewhere,
        args!["--out", "../run", "--resume", "--epochs", "2", "--workers", "2", "--quiet"],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(last_epoch(&root.join("run")), 2);
    // Flags that would change the run are refused on resume, --preset included.
    let o =
        train_cmd(root, args!["--out", "run", "--resume", "--preset", "tiny"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--preset"), "{}", stderr(&o));

    // A moved dataset: the error says how to go on, and --data on resume points at it.
    std::fs::rename(root.join("data"), root.join("moved")).unwrap();
    let o = train_cmd(root, args!["--out", "run", "--resume", "--epochs", "3", "--quiet"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--data"), "{}", stderr(&o));
    let o = train_cmd(
        root,
        args!["--out", "run", "--resume", "--epochs", "3", "--data", "moved", "--quiet"],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(last_epoch(&root.join("run")), 3);
    let recorded =
        common::run_json(&root.join("run"))["config"]["data"].as_str().unwrap().to_string();
    assert_eq!(Path::new(&recorded), root.join("moved").canonicalize().unwrap());

    // Fewer epochs than the run has done would train nothing: refused, not a silent success.
    let o = train_cmd(root, args!["--out", "run", "--resume", "--epochs", "2"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("already trained 3 epochs"), "{}", stderr(&o));

    // A dataset that gained a sample would split differently: refused, not re-split.
    let image = walk(&root.join("moved"))
        .into_iter()
        .find(|p| p.extension().is_some_and(|e| e == "png"))
        .unwrap();
    let stem = image.file_stem().unwrap().to_string_lossy().into_owned();
    for suffix in [".png", "_depth.npy", "_depth_mask.npy"] {
        std::fs::copy(
            image.with_file_name(format!("{stem}{suffix}")),
            image.with_file_name(format!("{stem}9{suffix}")),
        )
        .unwrap();
    }
    let o = train_cmd(root, args!["--out", "run", "--resume", "--epochs", "4", "--quiet"])
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("no longer gives the split") && err.contains("recorded"), "{err}");
    assert_eq!(last_epoch(&root.join("run")), 3);

    // predict verifies the checkpoint before using it.
    let weights = root.join("run/best/weights.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() - 1]).unwrap();
    let photo = root.join("photo.png");
    image::RgbImage::from_pixel(20, 20, image::Rgb([90, 100, 110])).save(&photo).unwrap();
    let o = depthkit(args![
        "predict",
        "--model",
        root.join("run"),
        "--out",
        root.join("pred"),
        "--quiet",
        photo
    ]);
    let err = stderr(&o);
    assert_ne!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("best") && err.contains("incomplete or corrupt"), "{err}");
}

/// Sends `signal` to the process `pid` with kill(1).
#[cfg(unix)]
fn signal(pid: u32, signal: &str) {
    let s = Command::new("kill").args([signal, &pid.to_string()]).status().unwrap();
    assert!(s.success());
}

/// Waits until `path` exists (or the child exits, or 120 s pass).
#[cfg(unix)]
fn wait_for(child: &mut std::process::Child, path: &Path) {
    let t0 = std::time::Instant::now();
    while !path.exists() {
        if child.try_wait().unwrap().is_some() || t0.elapsed().as_secs() > 120 {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

#[test]
#[cfg(unix)]
fn sigterm_saves_last_like_ctrl_c_and_resume_continues() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    let mut child = train_cmd(dir.path(), args!["--data", data, "--out", run, "--epochs", "1000"])
        .args(TINY)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&mut child, &run.join("last"));
    signal(child.id(), "-TERM");
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert!(matches!(o.status.code(), Some(130 | 143)), "{:?}: {err}", o.status);
    assert!(err.contains("interrupted after") && err.contains("--resume"), "{err}");
    assert!(run.join("last/manifest.json").is_file());
    assert!(leftovers(&run).is_empty(), "{:?}", leftovers(&run));
    let done = last_epoch(&run);
    let o = train_cmd(
        dir.path(),
        args!["--out", run, "--resume", "--epochs", (done + 1).to_string(), "--quiet"],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(last_epoch(&run), done + 1);
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, done + 2, "{csv}");
}

#[test]
#[cfg(unix)]
fn sigkill_at_random_moments_always_leaves_a_run_that_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    // Delays drawn from the clock (printed, to replay a failure by hand).
    let mut seed =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos()
            as u64
            | 1;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    for round in 0..8 {
        let mut cmd = if round == 0 {
            let mut c = train_cmd(dir.path(), args!["--data", data, "--out", run]);
            c.args(TINY);
            c
        } else {
            train_cmd(dir.path(), args!["--out", run, "--resume", "--quiet"])
        };
        let mut child =
            cmd.args(["--epochs", "1000"]).stderr(std::process::Stdio::piped()).spawn().unwrap();
        wait_for(&mut child, &run.join("run.json"));
        // Odd rounds aim inside a save: from the moment this process's temporary folder appears.
        if round % 2 == 1 {
            let t0 = std::time::Instant::now();
            let own = format!(".tmp-{}", child.id());
            while !leftovers(&run).iter().any(|n| n.ends_with(&own)) && t0.elapsed().as_secs() < 60
            {
                if child.try_wait().unwrap().is_some() {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        let delay = if round % 2 == 1 { next() % 400 } else { 200 + next() % 2500 };
        eprintln!("round {round}: SIGKILL after {delay} ms");
        std::thread::sleep(std::time::Duration::from_millis(delay));
        if let Some(status) = child.try_wait().unwrap() {
            let o = child.wait_with_output().unwrap();
            panic!("round {round}: exited by itself ({status:?}): {}", stderr(&o));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        // What the kill interrupted (a save, when leftovers are listed), for the log.
        eprintln!("round {round}: left {:?}", leftovers(&run));
    }
    // Then a resume trains at least one more epoch and stops cleanly on Ctrl-C.
    let mut child =
        train_cmd(dir.path(), args!["--out", run, "--resume", "--quiet", "--epochs", "1000"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stderr.take().unwrap()));
    let mut seen = Vec::new();
    loop {
        let line = lines.next().map(|l| l.unwrap());
        let Some(line) = line else { panic!("the resume ended early: {}", seen.join("\n")) };
        let epoch_done = line.contains(": train loss");
        seen.push(line);
        if epoch_done {
            break;
        }
    }
    signal(child.id(), "-INT");
    let rest: Vec<String> = lines.map(|l| l.unwrap()).collect();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{}\n{}", seen.join("\n"), rest.join("\n"));
    assert!(leftovers(&run).is_empty(), "{:?}", leftovers(&run));
    let done = last_epoch(&run);
    let o = train_cmd(
        dir.path(),
        args!["--out", run, "--resume", "--quiet", "--epochs", (done + 1).to_string()],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(last_epoch(&run), done + 1);
    assert!(leftovers(&run).is_empty(), "{:?}", leftovers(&run));
}
