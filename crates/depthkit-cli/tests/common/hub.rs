//! A stand-in for the Hugging Face hub on 127.0.0.1: `GET /{org}/{name}/resolve/{rev}/{file}`
//! answered from a local folder per repository (whole files or a `Range: bytes=a-b`, with
//! `x-repo-commit` and `etag` as the hub sends them; 404 with `x-error-code: EntryNotFound`
//! for other files).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};

/// The commit every served repository reports.
pub const COMMIT: &str = "89abcdef0123456789abcdef0123456789abcdef";

/// Serves `repos` (`org/name` → folder) until the test process ends; returns the endpoint
/// for `HF_ENDPOINT`.
pub fn serve(repos: Vec<(String, PathBuf)>) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("addr");
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let repos = repos.clone();
            std::thread::spawn(move || answer(stream, &repos));
        }
    });
    format!("http://{addr}")
}

/// The file a request path names, if a served repository has it.
fn file_of(target: &str, repos: &[(String, PathBuf)]) -> Option<PathBuf> {
    repos.iter().find_map(|(repo, root)| {
        let rest = target.strip_prefix(&format!("/{repo}/resolve/"))?;
        let (_rev, file) = rest.split_once('/')?;
        let path = root.join(file);
        path.is_file().then_some(path)
    })
}

fn answer(mut stream: TcpStream, repos: &[(String, PathBuf)]) {
    let mut reader = BufReader::new(stream.try_clone().expect("clone"));
    let mut line = String::new();
    if reader.read_line(&mut line).is_err() {
        return;
    }
    let target = line.split_whitespace().nth(1).unwrap_or("/").to_string();
    let mut range: Option<(usize, Option<usize>)> = None;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
        if let Some(r) = h.to_ascii_lowercase().strip_prefix("range: bytes=") {
            let (a, b) = r.trim().split_once('-').unwrap_or((r.trim(), ""));
            range = Some((a.parse().unwrap_or(0), b.parse().ok()));
        }
    }
    let body = file_of(&target, repos).and_then(|p: PathBuf| std::fs::read(Path::new(&p)).ok());
    let Some(body) = body else {
        let _ = stream.write_all(
            b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nx-error-code: EntryNotFound\r\nConnection: close\r\n\r\n",
        );
        return;
    };
    let etag = format!(
        "\"{:x}-{}\"",
        body.iter().fold(0u64, |h, &b| h.wrapping_mul(31) ^ u64::from(b)),
        body.len()
    );
    let size = body.len();
    let (status, part, extra) = match range {
        Some((a, b)) if size > 0 => {
            let end = b.unwrap_or(size - 1).min(size - 1);
            let a = a.min(end);
            (
                "206 Partial Content",
                &body[a..=end],
                format!("Content-Range: bytes {a}-{end}/{size}\r\n"),
            )
        }
        _ => ("200 OK", &body[..], String::new()),
    };
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Length: {}\r\nETag: {etag}\r\nx-repo-commit: {COMMIT}\r\n{extra}Connection: close\r\n\r\n",
        part.len()
    );
    let _ = stream.write_all(head.as_bytes());
    let _ = stream.write_all(part);
    let _ = stream.flush();
    let mut rest = Vec::new();
    let _ = reader.read_to_end(&mut rest);
}
