//! A small HTTP/1.1 client over a plain `TcpStream`, for the server tests: one request per
//! connection, every byte under the test's control (partial bodies, early disconnects,
//! `Expect: 100-continue`).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// A response: status, headers (names lower case) and the whole body.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.text()))
    }
}

/// Opens a connection with generous timeouts (a test that hangs fails instead).
pub fn connect(addr: &str) -> TcpStream {
    let stream = TcpStream::connect(addr).unwrap_or_else(|e| panic!("connect {addr}: {e}"));
    stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    stream.set_write_timeout(Some(Duration::from_secs(60))).unwrap();
    stream
}

/// The request head: `method path`, `Host`, the given headers and `Connection: close`.
pub fn head(method: &str, path: &str, headers: &[(&str, &str)]) -> Vec<u8> {
    let mut h = format!("{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n");
    for (k, v) in headers {
        h += &format!("{k}: {v}\r\n");
    }
    h += "\r\n";
    h.into_bytes()
}

/// Sends a request with `body` (and its Content-Length) and reads the response.
pub fn request(
    addr: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> std::io::Result<Response> {
    let mut stream = connect(addr);
    let len = body.len().to_string();
    let mut all: Vec<(&str, &str)> = headers.to_vec();
    if method != "GET" || !body.is_empty() {
        all.push(("Content-Length", &len));
    }
    let mut bytes = head(method, path, &all);
    bytes.extend_from_slice(body);
    stream.write_all(&bytes)?;
    read_response(&mut stream)
}

pub fn get(addr: &str, path: &str) -> Response {
    request(addr, "GET", path, &[], &[]).unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

/// POSTs `body` with a Content-Type.
pub fn post(addr: &str, path: &str, content_type: &str, body: &[u8]) -> Response {
    request(addr, "POST", path, &[("Content-Type", content_type)], body)
        .unwrap_or_else(|e| panic!("POST {path}: {e}"))
}

/// Declares `declared` bytes with `Expect: 100-continue` and sends them only if the server
/// asks for them (it answers an oversized declaration at once, without reading).
pub fn post_expecting(addr: &str, path: &str, declared: usize) -> std::io::Result<Response> {
    let mut stream = connect(addr);
    let len = declared.to_string();
    let headers =
        [("Content-Type", "image/png"), ("Content-Length", &len), ("Expect", "100-continue")];
    stream.write_all(&head("POST", path, &headers))?;
    let first = read_response(&mut stream)?;
    if first.status != 100 {
        return Ok(first);
    }
    stream.write_all(&vec![0u8; declared])?;
    read_response(&mut stream)
}

/// Reads one response (a `100 Continue` is returned as such, with what follows left unread
/// only when the server sent nothing more yet).
pub fn read_response(stream: &mut TcpStream) -> std::io::Result<Response> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 64 << 10];
    let head_end = loop {
        if let Some(i) = find(&buf, b"\r\n\r\n") {
            break i;
        }
        let n = stream.read(&mut chunk)?;
        if n == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!("connection closed before a response head ({} bytes)", buf.len()),
            ));
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let mut lines = head.split("\r\n");
    let status: u16 =
        lines
            .next()
            .and_then(|l| l.split(' ').nth(1))
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| std::io::Error::other(format!("bad status line in {head:?}")))?;
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut body = buf[head_end + 4..].to_vec();
    if status == 100 {
        return Ok(Response { status, headers, body: Vec::new() });
    }
    let length =
        headers.iter().find(|(k, _)| k == "content-length").and_then(|(_, v)| v.parse().ok());
    match length {
        Some(n) => {
            while body.len() < n {
                let got = stream.read(&mut chunk)?;
                if got == 0 {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        format!("body ended at {} of {n} bytes", body.len()),
                    ));
                }
                body.extend_from_slice(&chunk[..got]);
            }
            body.truncate(n);
        }
        None => {
            stream.read_to_end(&mut body)?;
        }
    }
    Ok(Response { status, headers, body })
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// A `multipart/form-data` body with one file field; returns the body and its Content-Type.
pub fn multipart(field: &str, file_name: &str, data: &[u8]) -> (Vec<u8>, String) {
    let boundary = "depthkit-test-boundary-7d1f";
    let mut body = format!(
        "--{boundary}\r\nContent-Disposition: form-data; name=\"note\"\r\n\r\nhello\r\n\
         --{boundary}\r\nContent-Disposition: form-data; name=\"{field}\"; filename=\"{file_name}\"\r\n\
         Content-Type: application/octet-stream\r\n\r\n"
    )
    .into_bytes();
    body.extend_from_slice(data);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    (body, format!("multipart/form-data; boundary={boundary}"))
}
