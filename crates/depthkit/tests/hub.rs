//! The hub download path against a real local HTTP server that serves the hub's file layout
//! (`/{repo}/resolve/{revision}/{file}` with `x-repo-commit`, `etag` and range support), and
//! the offline mode's error message.
#![cfg(feature = "hub")]

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

const REPO: &str = "depthkit-test/tiny-relative";
const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";

/// A minimal hub: answers GET (with an optional `Range: bytes=a-b`) for files of `root`.
fn serve(root: PathBuf, hits: Arc<AtomicUsize>) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr");
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let root = root.clone();
            let hits = hits.clone();
            std::thread::spawn(move || handle(stream, &root, &hits));
        }
    });
    format!("http://{addr}")
}

fn handle(mut stream: TcpStream, root: &Path, hits: &AtomicUsize) {
    let mut reader = BufReader::new(stream.try_clone().expect("clone"));
    let mut line = String::new();
    if reader.read_line(&mut line).is_err() {
        return;
    }
    let target = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let mut range: Option<(u64, Option<u64>)> = None;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
        let lower = h.to_ascii_lowercase();
        if let Some(r) = lower.strip_prefix("range: bytes=") {
            let r = r.trim();
            let (a, b) = r.split_once('-').unwrap_or((r, ""));
            range = Some((a.parse().unwrap_or(0), b.parse().ok()));
        }
    }
    hits.fetch_add(1, Ordering::SeqCst);
    let prefix = format!("/{REPO}/resolve/main/");
    let file = target.strip_prefix(&prefix).map(|f| root.join(f));
    let body = file.as_ref().and_then(|f| std::fs::read(f).ok());
    let Some(body) = body else {
        let _ = stream.write_all(
            b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nx-error-code: EntryNotFound\r\nConnection: close\r\n\r\n",
        );
        return;
    };
    let size = body.len() as u64;
    let etag =
        format!("\"{:x}-{size}\"", body.iter().fold(0u64, |h, &b| h.wrapping_mul(31) ^ b as u64));
    let (status, slice, extra) = match range {
        Some((a, b)) => {
            let end = b.unwrap_or(size.saturating_sub(1)).min(size.saturating_sub(1));
            let part =
                &body[a.min(size) as usize..=(end as usize).max(a as usize).min(body.len() - 1)];
            (
                "206 Partial Content",
                part.to_vec(),
                format!("Content-Range: bytes {a}-{end}/{size}\r\n"),
            )
        }
        None => ("200 OK", body.clone(), String::new()),
    };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Length: {}\r\nETag: {etag}\r\nx-repo-commit: {COMMIT}\r\n{extra}Connection: close\r\n\r\n",
        slice.len()
    );
    let _ = stream.write_all(head.as_bytes());
    let _ = stream.write_all(&slice);
    let _ = stream.flush();
    let mut rest = Vec::new();
    let _ = reader.read_to_end(&mut rest);
}

/// Everything that depends on the process environment runs in this one test, in order.
#[test]
fn downloads_into_the_standard_cache_and_honours_offline_mode() {
    let hits = Arc::new(AtomicUsize::new(0));
    let endpoint = serve(common::tiny_model("tiny-relative"), hits.clone());
    let home = tempfile::tempdir().expect("tempdir");
    std::env::set_var("HF_HOME", home.path());
    std::env::set_var("HF_ENDPOINT", &endpoint);
    std::env::remove_var("HF_HUB_OFFLINE");

    // Offline with an empty cache: a clear error that names the model and the cache.
    std::env::set_var("HF_HUB_OFFLINE", "1");
    let err = depthkit::hub::resolve(REPO).unwrap_err().to_string();
    assert!(err.contains(REPO) && err.contains("HF_HUB_OFFLINE"), "{err}");
    assert_eq!(hits.load(Ordering::SeqCst), 0, "offline mode must not touch the network");
    std::env::remove_var("HF_HUB_OFFLINE");

    // Online: files land in $HF_HOME/hub/models--org--name/snapshots/<commit>/.
    let files = depthkit::hub::resolve(REPO).expect("download");
    let snapshot =
        home.path().join("hub/models--depthkit-test--tiny-relative/snapshots").join(COMMIT);
    assert_eq!(files.config.as_deref(), Some(snapshot.join("config.json").as_path()));
    assert_eq!(files.weights, snapshot.join("model.safetensors"));
    assert!(files.preprocessor.is_some());
    let original =
        std::fs::read(common::tiny_model("tiny-relative").join("model.safetensors")).expect("read");
    assert_eq!(std::fs::read(&files.weights).expect("read cached"), original);
    let model = depthkit::pipeline::DepthAnything::from_files(&files, &Default::default())
        .expect("the downloaded model loads");
    assert_eq!(model.kind(), depthkit::models::DepthKind::Relative);

    // Offline again: now served from the cache, without a request.
    let before = hits.load(Ordering::SeqCst);
    std::env::set_var("HF_HUB_OFFLINE", "1");
    let cached = depthkit::hub::resolve(REPO).expect("from cache");
    assert_eq!(cached.weights, files.weights);
    assert_eq!(hits.load(Ordering::SeqCst), before);
    std::env::remove_var("HF_HUB_OFFLINE");

    // A repository the server does not have: an error naming it and the endpoint.
    let err = depthkit::hub::resolve("depthkit-test/missing").unwrap_err().to_string();
    assert!(err.contains("depthkit-test/missing") && err.contains(&endpoint), "{err}");

    // The training's pretrained encoder weights come through the same door: from the cache
    // offline, a clear error for a repository without weights.
    use depthkit::train::pretrained::resolve_pretrained;
    std::env::set_var("HF_HUB_OFFLINE", "1");
    let before = hits.load(Ordering::SeqCst);
    assert_eq!(resolve_pretrained(REPO).expect("pretrained from the cache"), files.weights);
    assert_eq!(hits.load(Ordering::SeqCst), before);
    let err = resolve_pretrained("depthkit-test/missing").unwrap_err().to_string();
    assert!(err.contains("HF_HUB_OFFLINE") && err.contains("--pretrained none"), "{err}");
    std::env::remove_var("HF_HUB_OFFLINE");
    let err = resolve_pretrained("depthkit-test/missing").unwrap_err().to_string();
    assert!(err.contains("cannot download the pretrained weights"), "{err}");
}
