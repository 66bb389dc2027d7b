//! Large runs: `predict --shard I/N`, `--from-list`, `--log` and a killed run resumed with
//! `--skip-existing`, on the real binary and the committed tiny model.

#[macro_use]
mod common;

use common::{files_under, stderr, tiny_model};

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsStr;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant, SystemTime};

fn image(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../depthkit/tests/fixtures/depth_anything/images")
        .join(name)
}

/// `<dir>/in/<sub>/<prefix>NN.png` for `n` copies of a small fixture image, in two sub-folders.
fn folder(dir: &Path, n: usize) -> PathBuf {
    let input = dir.join("in");
    for i in 0..n {
        let sub = input.join(if i % 2 == 0 { "a" } else { "b" });
        std::fs::create_dir_all(&sub).unwrap();
        std::fs::copy(image("gray_300x200.png"), sub.join(format!("p{i:02}.png"))).unwrap();
    }
    input
}

fn predict_cmd(out: &Path, extra: &[&OsStr]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_depthkit"));
    c.args(args!["predict", "--model", tiny_model(), "--quiet", "--out", out])
        .args(extra)
        .env("HF_HUB_OFFLINE", "1");
    c
}

fn predict(out: &Path, extra: &[&OsStr]) -> Output {
    predict_cmd(out, extra).output().expect("run depthkit")
}

/// The log's lines as (input, status) pairs; panics on a line that is not whole JSON.
fn log_lines(log: &Path) -> Vec<(String, String)> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .map(|l| {
            let v: serde_json::Value =
                serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}"));
            (v["input"].as_str().unwrap_or("").to_string(), v["status"].as_str().unwrap().into())
        })
        .collect()
}

/// Every file under `dir`, relative to it, with its modification time.
fn files(dir: &Path) -> BTreeMap<PathBuf, SystemTime> {
    let time = |p: &PathBuf| dir.join(p).metadata().unwrap().modified().unwrap();
    files_under(dir).into_iter().map(|p| (p.clone(), time(&p))).collect()
}

/// The inputs each shard of `n` logged as written.
fn run_shards(inputs: &Path, out: &Path, log: &Path, n: usize) -> Vec<BTreeSet<String>> {
    (0..n)
        .map(|i| {
            let before = log_lines(log).len();
            let o = predict(out, args!["--shard", format!("{i}/{n}"), "--log", log, inputs]);
            assert!(o.status.success(), "{}", stderr(&o));
            log_lines(log)[before..]
                .iter()
                .map(|(input, status)| {
                    assert_eq!(status, "ok", "{input}");
                    input.clone()
                })
                .collect()
        })
        .collect()
}

#[test]
fn shards_cover_every_input_once_and_keep_their_files_when_others_are_added() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = folder(dir.path(), 12);
    let (out, log) = (dir.path().join("out"), dir.path().join("run.jsonl"));
    let shards = run_shards(&inputs, &out, &log, 3);
    let all: Vec<&String> = shards.iter().flatten().collect();
    let distinct: BTreeSet<&String> = all.iter().copied().collect();
    assert_eq!(all.len(), 12, "{shards:?}");
    assert_eq!(distinct.len(), 12, "an input in two shards: {shards:?}");
    assert!(shards.iter().all(|s| !s.is_empty()), "{shards:?}");
    assert_eq!(files(&out).len(), 24, "{:?}", files(&out).keys());

    // Two more files and one fewer: the files that stay keep their shard.
    std::fs::remove_file(inputs.join("a/p00.png")).unwrap();
    std::fs::copy(image("gray_300x200.png"), inputs.join("a/new1.png")).unwrap();
    std::fs::copy(image("gray_300x200.png"), inputs.join("b/new2.png")).unwrap();
    let (out2, log2) = (dir.path().join("out2"), dir.path().join("run2.jsonl"));
    let again = run_shards(&inputs, &out2, &log2, 3);
    for (before, after) in shards.iter().zip(&again) {
        let kept: BTreeSet<&String> = before.iter().filter(|p| Path::new(p).exists()).collect();
        let still: BTreeSet<&String> = after.iter().filter(|p| before.contains(*p)).collect();
        assert_eq!(kept, still, "a file changed shard: {before:?} -> {after:?}");
    }
    assert_eq!(again.iter().map(BTreeSet::len).sum::<usize>(), 13);
}

#[test]
fn inputs_come_from_a_list_file_or_stdin_and_problems_are_logged() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = folder(dir.path(), 3);
    let list = dir.path().join("list.txt");
    let missing = dir.path().join("missing.png");
    let lines = format!(
        "{}\n\n{}\r\n{}\n",
        inputs.join("a/p00.png").display(),
        inputs.join("b/p01.png").display(),
        missing.display()
    );
    std::fs::write(&list, lines).unwrap();
    let (out, log) = (dir.path().join("out"), dir.path().join("run.jsonl"));
    let o = predict(&out, args!["--from-list", list, "--log", log]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("missing.png"), "{}", stderr(&o));
    let lines = log_lines(&log);
    let status: BTreeMap<String, String> = lines.iter().cloned().collect();
    assert_eq!(lines.len(), 3, "{lines:?}");
    assert_eq!(status[&missing.display().to_string()], "error");
    assert_eq!(status.values().filter(|s| *s == "ok").count(), 2);
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("\"message\"") && text.contains("\"outputs\""), "{text}");

    // From stdin, together with an argument.
    let out2 = dir.path().join("out2");
    let mut child = predict_cmd(&out2, args!["--from-list", "-", inputs.join("a/p02.png")])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let line = format!("{}\n", inputs.join("b/p01.png").display());
    child.stdin.take().unwrap().write_all(line.as_bytes()).unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(files(&out2).len(), 4);

    // An empty list is an error, not a silent success.
    let empty = dir.path().join("empty.txt");
    std::fs::write(&empty, "\n\n").unwrap();
    let o = predict(&dir.path().join("out3"), args!["--from-list", empty]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("lists no paths"), "{}", stderr(&o));
    assert!(!dir.path().join("out3").exists());
}

#[test]
fn a_killed_run_resumed_with_skip_existing_ends_complete_and_writes_nothing_twice() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = folder(dir.path(), 40);
    let (out, log) = (dir.path().join("out"), dir.path().join("run.jsonl"));
    let mut child = predict_cmd(&out, args!["--log", log, inputs]).spawn().unwrap();
    let start = Instant::now();
    while log_lines(&log).len() < 3 && start.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL: no chance to finish the current image
    child.wait().unwrap();
    let first = log_lines(&log);
    let written_first = files(&out);
    if first.len() == 40 {
        return; // finished before the kill on this machine: nothing to resume
    }

    let o = predict(&out, args!["--skip-existing", "--log", log, inputs]);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = files(&out);
    assert_eq!(after.len(), 80, "missing or left-over files: {:?}", after.keys());
    assert!(after.keys().all(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.')));
    for (path, t) in &written_first {
        if first.iter().any(|(input, s)| s == "ok" && path_of(input, &inputs) == stem_dir(path)) {
            assert_eq!(after[path], *t, "{} was written twice", path.display());
        }
    }
    let mut oks: BTreeMap<String, usize> = BTreeMap::new();
    for (input, status) in log_lines(&log) {
        if status == "ok" {
            *oks.entry(input).or_default() += 1;
        }
    }
    assert_eq!(oks.len(), 40);
    assert!(oks.values().all(|&n| n == 1), "an input written twice: {oks:?}");
    for (path, _) in after.iter().filter(|(p, _)| p.extension() == Some(OsStr::new("npy"))) {
        let bytes = std::fs::read(out.join(path)).unwrap();
        assert!(bytes.starts_with(b"\x93NUMPY") && bytes.len() > 300 * 200 * 4, "{path:?}");
    }
}

/// `in/a/p00.png` → `a/p00`, the output base of an input.
fn path_of(input: &str, inputs: &Path) -> PathBuf {
    Path::new(input).strip_prefix(inputs).unwrap().with_extension("")
}

/// `a/p00.npy` → `a/p00`.
fn stem_dir(output: &Path) -> PathBuf {
    output.with_extension("")
}
