//! `--api-key-file`: a bearer token required on every route but the health checks and the
//! page's static files.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use depthkit::fsutil::{self, shown};

use super::error::ApiError;

/// Routes that answer without a key: orchestrators probe them with no credentials.
const OPEN_ROUTES: &[&str] = &["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"];

/// Whether a path answers without a key: the health checks, and the page with its static
/// assets (they hold no data; the page asks for the key and sends it with each API call).
pub fn is_open(path: &str) -> bool {
    OPEN_ROUTES.contains(&path) || path == "/" || path.starts_with("/assets/")
}

/// Reads the key: the file's text without surrounding white space, one line, at least 16
/// characters (a short key is easy to guess), only visible ASCII (it travels in a header).
pub fn read_key(path: &Path) -> anyhow::Result<String> {
    let bytes = fsutil::read_bounded(path, 64 << 10)
        .with_context(|| format!("--api-key-file {}", shown(path)))?;
    let text = String::from_utf8(bytes)
        .map_err(|_| anyhow::anyhow!("--api-key-file {}: not UTF-8 text", shown(path)))?;
    let key = text.trim();
    anyhow::ensure!(
        key.len() >= 16,
        "--api-key-file {}: the key is {} characters; use at least 16 (e.g. `openssl rand -hex 32`)",
        shown(path),
        key.len()
    );
    anyhow::ensure!(
        key.bytes().all(|b| b.is_ascii_graphic()),
        "--api-key-file {}: the key must be one line of visible ASCII characters",
        shown(path)
    );
    Ok(key.to_string())
}

/// Compares in time that depends on the lengths only, so that timing does not reveal how
/// much of a guess was right.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The middleware: 401 unless the request carries `Authorization: Bearer <key>`.
pub async fn require(
    State((key, max_body)): State<(Arc<Option<String>>, usize)>,
    req: Request,
    next: Next,
) -> Response {
    let Some(key) = key.as_deref() else { return next.run(req).await };
    if is_open(req.uri().path()) {
        return next.run(req).await;
    }
    let v2 = req.uri().path().starts_with("/v2");
    let given = req.headers().get(header::AUTHORIZATION).map(|v| v.as_bytes());
    let token = given.and_then(|v| {
        let (scheme, rest) = v.split_at(v.iter().position(|&b| b == b' ')?);
        scheme.eq_ignore_ascii_case(b"bearer").then(|| rest.trim_ascii())
    });
    match token {
        Some(t) if same(t, key.as_bytes()) => next.run(req).await,
        Some(_) => {
            unauthorized(req, max_body, "the bearer token does not match the server's key", v2)
                .await
        }
        None => {
            let message = "this server needs an API key: send Authorization: Bearer <key>";
            unauthorized(req, max_body, message, v2).await
        }
    }
}

async fn unauthorized(req: Request, max_body: usize, message: &str, v2: bool) -> Response {
    let err = ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message);
    let err = if v2 { err.v2() } else { err };
    super::input::refuse(req, max_body, err).await.into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_compare_whole() {
        assert!(same(b"abcdefgh", b"abcdefgh"));
        assert!(!same(b"abcdefgh", b"abcdefgX"));
        assert!(!same(b"abc", b"abcd"));
    }

    #[test]
    fn short_or_odd_keys_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("key");
        std::fs::write(&p, "short\n").unwrap();
        assert!(read_key(&p).unwrap_err().to_string().contains("at least 16"));
        std::fs::write(&p, "0123456789abcdef 0123\n").unwrap();
        assert!(read_key(&p).is_err());
        std::fs::write(&p, "  0123456789abcdef0123\n").unwrap();
        assert_eq!(read_key(&p).unwrap(), "0123456789abcdef0123");
    }
}
