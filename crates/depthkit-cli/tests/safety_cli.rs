//! Nothing lost, nothing hangs: the real binary on careless and hostile inputs.
//!
//! Each test is a case that once lost data, hung, or misled; it runs the real `depthkit`
//! binary and checks the message, the exit status and what is (and is not) on disk.

#[macro_use]
mod common;

use common::{depthkit, stderr, tiny_model};

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn image(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/depth_anything/images")
        .join(name)
}

/// File names directly in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| rd.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

/// `<dir>/in/` holding `n` copies of the fixture image `name`, called `<prefix>00.png`, ...
fn copies(dir: &Path, name: &str, prefix: &str, n: usize) -> PathBuf {
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    for i in 0..n {
        std::fs::copy(image(name), input.join(format!("{prefix}{i:02}.png"))).unwrap();
    }
    input
}

/// A 16-sample synthetic dataset `<dir>/data` and a plain file `<dir>/a-file`.
fn dataset_and_file(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("data");
    let o = depthkit(args!["synth", "--out", data, "--scenes", "1", "--size", "16x12"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let file = dir.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    (data, file)
}

/// Asserts that `o` exited with `code` and that its messages contain `want`.
fn fails_with(o: &std::process::Output, code: i32, want: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(code), "{err}");
    assert!(err.contains(want), "expected {want:?} in: {err}");
}

fn predict(out: &Path, extra: &[&std::ffi::OsStr]) -> std::process::Output {
    let model = tiny_model();
    let mut a: Vec<&std::ffi::OsStr> =
        args!["predict", "--model", model, "--quiet", "--out", out].to_vec();
    a.extend_from_slice(extra);
    depthkit(&a)
}

#[test]
fn out_equal_to_the_input_folder_never_replaces_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(image("rgb_640x480.png"), input.join("a.png")).unwrap();
    let original = std::fs::read(input.join("a.png")).unwrap();
    for extra in [&[][..], args!["--overwrite"]] {
        let mut a = extra.to_vec();
        a.push(input.as_os_str());
        let o = predict(&input, &a);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(std::fs::read(input.join("a.png")).unwrap(), original, "the input was replaced");
        // The depth PNG takes the whole file name, and earlier outputs are not inputs.
        assert_eq!(names(&input), ["a.png", "a.png.npy", "a.png.png"], "{}", stderr(&o));
    }
    // --out inside the input folder: never scanned.
    let nested = input.join("depth");
    for _ in 0..2 {
        let o = predict(&nested, args!["--skip-existing", input]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    assert_eq!(names(&nested), ["a.npy", "a.png"]);
}

#[test]
fn output_names_are_unique_by_construction() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(image("rgb_640x480.png"), input.join("x.png")).unwrap();
    std::fs::copy(image("rgb_800x600.jpg"), input.join("x.jpg")).unwrap();
    std::fs::copy(image("gray_300x200.png"), input.join("x-2.png")).unwrap();
    std::fs::copy(image("gray_300x200.png"), input.join("y_color.png")).unwrap();
    std::fs::copy(image("rgb_640x480.png"), input.join("y.png")).unwrap();
    let out = dir.path().join("out");
    for extra in [&[][..], args!["--overwrite"]] {
        let mut a = vec![std::ffi::OsStr::new("--color"), std::ffi::OsStr::new("jet")];
        a.extend_from_slice(extra);
        a.push(input.as_os_str());
        let o = predict(&out, &a);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let got = names(&out);
    let npys: Vec<&String> = got.iter().filter(|n| n.ends_with(".npy")).collect();
    assert_eq!(
        npys,
        ["x-2.npy", "x.jpg.npy", "x.png.npy", "y.png.npy", "y_color.png.npy"],
        "{got:?}"
    );
    assert_eq!(got.len(), 15, "{got:?}");
    // Each .npy has its own image's size: nothing was written twice.
    let shape = |n: &str| depthkit::npy::read_npy(&out.join(n)).unwrap().shape;
    assert_eq!(shape("x.png.npy"), [480, 640]);
    assert_eq!(shape("x.jpg.npy"), [600, 800]);
    assert_eq!(shape("x-2.npy"), [200, 300]);

    // The same file name from two arguments cannot be told apart: refused before any work.
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(image("gray_300x200.png"), other.join("x.png")).unwrap();
    let out2 = dir.path().join("out2");
    let o = predict(&out2, args![input.join("x.png"), other.join("x.png")]);
    fails_with(&o, 2, "separate runs");
    assert!(names(&out2).is_empty());
}

#[test]
fn overwrite_replaces_only_depthkits_own_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    // A user's picture where the depth PNG of `photo.jpg` would go.
    std::fs::copy(image("gray_300x200.png"), out.join("photo.png")).unwrap();
    let theirs = std::fs::read(out.join("photo.png")).unwrap();
    let input = dir.path().join("photo.jpg");
    std::fs::copy(image("rgb_800x600.jpg"), &input).unwrap();
    let o = predict(&out, args!["--overwrite", input]);
    fails_with(&o, 1, "not written by depthkit");
    assert_eq!(std::fs::read(out.join("photo.png")).unwrap(), theirs);
}

#[test]
fn stale_temporaries_are_cleaned_and_skip_existing_continues() {
    let dir = tempfile::tempdir().unwrap();
    let input = copies(dir.path(), "gray_300x200.png", "g", 3);
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    // What a killed run leaves: a temporary of a process that no longer exists.
    std::fs::write(out.join(".g00.npy.tmp-4194305-0"), vec![0u8; 1000]).unwrap();
    let o = predict(&out, args![input.join("g00.png")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(names(&out), ["g00.npy", "g00.png"]);
    let o = predict(&out, args!["--skip-existing", input]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("1 skipped"), "{}", stderr(&o));
    assert_eq!(names(&out).len(), 6);
}

#[test]
fn sigterm_stops_after_the_current_image_and_leaves_no_temporaries() {
    let dir = tempfile::tempdir().unwrap();
    let input = copies(dir.path(), "rgb_640x480.png", "p", 60);
    let out = dir.path().join("out");
    let child = Command::new(env!("CARGO_BIN_EXE_depthkit"))
        .args(args!["predict", "--model", tiny_model(), "--quiet", "--out", out, input])
        .env("HF_HUB_OFFLINE", "1")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !out.join("p00.npy").exists() && start.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    let written = names(&out);
    if written.len() == 120 {
        return; // finished before the signal arrived: nothing to check on this machine
    }
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.contains("--skip-existing"), "{err}");
    assert!(written.iter().all(|n| !n.starts_with('.')), "temporaries left: {written:?}");
    assert_eq!(written.len() % 2, 0, "an image with half its outputs: {written:?}");
    let o = predict(&out, args!["--skip-existing", input]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(names(&out).len(), 120);
}

#[test]
fn devices_fifos_and_huge_files_are_refused_without_reading_them() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(image("gray_300x200.png"), input.join("good.png")).unwrap();
    let fifo = input.join("f.png");
    let made = Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success());
    // A 3 GB sparse file named like an image.
    let big = dir.path().join("big.png");
    std::fs::File::create(&big).unwrap().set_len(3 << 30).unwrap();
    let out = dir.path().join("out");
    let start = Instant::now();
    let o = predict(&out, args![input, big, "/dev/zero"]);
    let err = stderr(&o);
    assert!(start.elapsed() < Duration::from_secs(60), "took {:?}", start.elapsed());
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("big.png") && err.contains("no known image signature"), "{err}");
    assert!(err.contains("/dev/zero") && err.contains("not a regular file"), "{err}");
    if made {
        assert!(err.contains("f.png") && err.contains("not a regular file"), "{err}");
    }
    assert_eq!(names(&out), ["good.npy", "good.png"], "{err}");
}

#[cfg(unix)]
#[test]
fn symlink_loops_are_read_once_and_links_in_out_cannot_lead_outside() {
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir_all(input.join("a")).unwrap();
    std::fs::copy(image("gray_300x200.png"), input.join("a/x.png")).unwrap();
    symlink("..", input.join("a/up")).unwrap();
    symlink(".", input.join("self")).unwrap();
    let out = dir.path().join("out");
    let start = Instant::now();
    let o = predict(&out, args![input]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(start.elapsed() < Duration::from_secs(60));
    assert!(stderr(&o).contains("symbolic link"), "{}", stderr(&o));
    assert_eq!(names(&out), ["a"]);
    assert_eq!(names(&out.join("a")), ["x.npy", "x.png"]);

    // A folder link planted inside --out must not carry outputs elsewhere.
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let out2 = dir.path().join("out2");
    std::fs::create_dir_all(&out2).unwrap();
    symlink(&elsewhere, out2.join("a")).unwrap();
    let o = predict(&out2, args![input]);
    fails_with(&o, 1, "leads outside --out");
    assert!(names(&elsewhere).is_empty());
}

#[test]
fn threads_are_capped_at_the_cores() {
    let dir = tempfile::tempdir().unwrap();
    let o =
        predict(&dir.path().join("out"), args!["--threads", "100000", image("gray_300x200.png")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("more than this machine's"), "{}", stderr(&o));
}

#[test]
fn sizes_are_checked_before_allocating() {
    for a in [
        &args!["bench", "--model", tiny_model(), "--size", "100000x100000"][..],
        args!["bench", "--model", tiny_model(), "--batch", "100000"],
        args!["bench", "--model", tiny_model(), "--batch", "0"],
        args!["bench", "--train-step", "--img-size", "100000"],
        args!["bench", "--train-step", "--batch", "1000000", "--img-size", "512"],
    ] {
        let o = depthkit(a);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {err}");
        assert!(err.starts_with("error: "), "{a:?}: {err}");
    }
}

#[test]
fn empty_folders_missing_outs_and_control_characters_get_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = predict(&dir.path().join("out"), args![empty]);
    fails_with(&o, 2, "no images found in");

    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let o = predict(&file, args![image("gray_300x200.png")]);
    fails_with(&o, 2, "is a file, not a folder");

    // A folder nobody may create files in, root included: refused before the model loads.
    if Path::new("/sys/kernel").is_dir() && std::fs::File::create("/sys/kernel/dk-probe").is_err() {
        let o = predict(Path::new("/sys/kernel"), args![image("gray_300x200.png")]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        let err = stderr(&o);
        assert!(err.contains("cannot write into --out /sys/kernel"), "{err}");
        assert!(!err.contains(".tmp-") && !err.contains("probe"), "names a temporary: {err}");
    }

    let forged = dir.path().join("x\nerror: forged.png");
    std::fs::write(&forged, b"not an image").unwrap();
    let o = predict(&dir.path().join("out3"), args![forged]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.lines().all(|l| !l.starts_with("error: forged")), "{err}");
    assert!(err.contains("x\\nerror: forged.png"), "{err}");
}

#[test]
fn demo_checks_its_flags_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let start = Instant::now();
    for bad in [&args!["--epochs", "0"][..], args!["--scenes", "0"]] {
        let mut a = args!["demo", "--quiet", "--out", out].to_vec();
        a.extend_from_slice(bad);
        let o = depthkit(&a);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(!out.exists(), "a refused demo left {}", out.display());
    }
    assert!(start.elapsed() < Duration::from_secs(20));
}

#[test]
fn show_keeps_figures_of_duplicate_stems_apart() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let o = depthkit(args![
        "synth",
        "--out",
        data,
        "--scenes",
        "1",
        "--size",
        "32x24",
        "--domains",
        "indoors",
        "--split",
        "train"
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The same views copied under val/: every stem twice.
    copy_tree(&data.join("train"), &data.join("val"));
    let out = dir.path().join("figs");
    let o = depthkit(args!["show", "--data", data, "--n", "100", "--out", out]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut figures = 0;
    count_files(&out, &mut figures);
    let mut samples = 0;
    count_suffix(&data, "_depth_mask.npy", &mut samples);
    assert_eq!(figures, samples, "{}", stderr(&o));
    assert!(stderr(&o).contains("other sample"), "{}", stderr(&o));
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_tree(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

fn count_files(dir: &Path, n: &mut usize) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.path().is_dir() {
            count_files(&e.path(), n);
        } else {
            *n += 1;
        }
    }
}

fn count_suffix(dir: &Path, suffix: &str, n: &mut usize) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.path().is_dir() {
            count_suffix(&e.path(), suffix, n);
        } else if e.file_name().to_string_lossy().ends_with(suffix) {
            *n += 1;
        }
    }
}

#[test]
fn other_commands_check_their_outputs_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let (data, file) = dataset_and_file(dir.path());
    let report = file.join("report.json");
    for (a, want) in [
        (&args!["show", "--data", data, "--out", file][..], "is a file, not a folder"),
        (args!["show", "--data", data, "--n", "0"], "--n must be at least 1"),
        (args!["eval", "--data", data, "--pred-dir", data, "--report", report], "is a file"),
        (args!["eval", "--data", data, "--pred-dir", data, "--report", data], "is a folder"),
    ] {
        let o = depthkit(a);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{a:?}: one message, not one per sample: {err}");
        assert!(err.contains(want), "{a:?}: {err}");
    }
}

#[test]
fn train_refuses_device_configs_and_file_run_folders_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (data, file) = dataset_and_file(dir.path());
    let run = dir.path().join("run");
    let start = Instant::now();
    for (a, want) in [
        (
            &args!["train", "--data", data, "--out", run, "--config", "/dev/zero"][..],
            "not a regular file",
        ),
        (args!["train", "--data", data, "--out", run, "--config", dir.path()], "a folder"),
        (
            args!["train", "--data", data, "--out", file, "--preset", "tiny"],
            "is a file, not a folder",
        ),
    ] {
        let o = depthkit(a);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {err}");
        assert!(err.contains(want), "{a:?}: {err}");
        assert!(!run.exists(), "{a:?} created the run folder");
    }
    assert!(start.elapsed() < Duration::from_secs(30), "took {:?}", start.elapsed());
}
