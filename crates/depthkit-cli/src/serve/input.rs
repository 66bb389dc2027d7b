//! Request bodies: read within the size limit, the image taken from a raw body or a multipart
//! form, and decoded off the async threads by the library's decoder.
//!
//! Nothing here touches the file system: the bytes are decoded in memory, and a multipart
//! file name is never used.

use std::future::{poll_fn, Future};
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes, HttpBody};
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{header, HeaderMap, StatusCode};
use depthkit::image_io::{self, ImageLimits};
use depthkit::Predictor;
use image::RgbImage;

use super::error::{self, ApiError};

/// The name decoding errors carry (there is no file).
const BODY_NAME: &str = "request body";

/// 413 for a body over `limit` bytes.
fn too_large(limit: usize) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "body_too_large",
        format!("the request body is larger than the limit of {limit} bytes (--max-body-mb)"),
    )
}

/// Refuses a declared length over the limit, and compressed bodies, before any byte is read.
pub fn check_headers(headers: &HeaderMap, limit: usize) -> Result<(), ApiError> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(too_large(limit));
    }
    if let Some(enc) = headers.get(header::CONTENT_ENCODING) {
        if !enc.as_bytes().eq_ignore_ascii_case(b"identity") {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_encoding",
                format!(
                    "Content-Encoding {}: send the body uncompressed (images are compressed \
                     already)",
                    String::from_utf8_lossy(enc.as_bytes())
                ),
            ));
        }
    }
    Ok(())
}

/// [`refuse`] for what [`check_headers`] refused: a declared length up to twice the limit is
/// read (it is about to arrive); beyond that the connection is closed unread.
pub async fn refuse_declared(req: Request, limit: usize, err: ApiError) -> ApiError {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok())
        .unwrap_or(0);
    if declared <= 2 * limit as u64 && !expects_continue(&req) {
        drain(req.into_body(), 2 * limit).await;
    }
    err
}

/// Reads a whole body, refusing it with 413 as soon as it passes `limit` bytes.
pub async fn read_body(mut body: Body, limit: usize, hint: Option<u64>) -> Result<Bytes, ApiError> {
    let mut buf = Vec::with_capacity(hint.unwrap_or(0).min(limit as u64) as usize);
    while let Some(frame) = poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
        let frame = frame.map_err(|e| {
            ApiError::bad_request("body_read", format!("cannot read the request body: {e}"))
        })?;
        if let Ok(data) = frame.into_data() {
            if buf.len() + data.len() > limit {
                // A little past the limit is read and dropped, for the answer's sake.
                drain(body, limit).await;
                return Err(too_large(limit));
            }
            buf.extend_from_slice(&data);
        }
    }
    Ok(Bytes::from(buf))
}

/// Reads and drops at most `cap` bytes of a body (until its end or an error).
async fn drain(mut body: Body, cap: usize) {
    let mut seen = 0usize;
    while seen <= cap {
        match poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
            Some(Ok(frame)) => seen += frame.data_ref().map_or(0, |d| d.len()),
            _ => return,
        }
    }
}

/// Answers `err` for a request whose body was not read, after reading it (at most `limit`
/// bytes): a client still sending when the server closes the connection gets a reset and
/// may never read the answer.
///
/// A client that sent `Expect: 100-continue` waits for the go-ahead before sending its body:
/// nothing is read then (reading would send the go-ahead), it gets the answer instead.
pub async fn refuse(req: Request, limit: usize, err: ApiError) -> ApiError {
    if !expects_continue(&req) {
        drain(req.into_body(), limit).await;
    }
    err
}

fn expects_continue(req: &Request) -> bool {
    req.headers()
        .get(header::EXPECT)
        .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"))
}

/// The media type of a request, lower case, without parameters (`None` when absent).
fn media_type(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(header::CONTENT_TYPE)?;
    let text = String::from_utf8_lossy(v.as_bytes());
    Some(text.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
}

/// The encoded image of a `/v1/depth` request: the raw body (`image/*`,
/// `application/octet-stream`, or no Content-Type), or the `image` field of a
/// `multipart/form-data` body (else its first file field).
pub async fn image_from_request(req: Request, limit: usize) -> Result<Bytes, ApiError> {
    if let Err(e) = check_headers(req.headers(), limit) {
        return Err(refuse_declared(req, limit, e).await);
    }
    let hint = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok());
    let bytes = match media_type(req.headers()).as_deref() {
        None | Some("application/octet-stream") => read_body(req.into_body(), limit, hint).await?,
        Some(t) if t.starts_with("image/") => read_body(req.into_body(), limit, hint).await?,
        Some("multipart/form-data") => from_multipart(req, limit).await?,
        Some(other) => {
            let other = other.to_string();
            return Err(refuse(
                req,
                limit,
                ApiError::new(
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "unsupported_media_type",
                    format!(
                    "Content-Type {other}: send the image as the body with Content-Type image/* \
                     or application/octet-stream, or as a multipart/form-data field named image"
                ),
                ),
            )
            .await);
        }
    };
    if bytes.is_empty() {
        return Err(ApiError::bad_request("empty_body", "the request carries no image (0 bytes)"));
    }
    Ok(bytes)
}

async fn from_multipart(req: Request, limit: usize) -> Result<Bytes, ApiError> {
    let bad = |e: axum::extract::multipart::MultipartError| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            too_large(limit)
        } else {
            ApiError::bad_request(
                "bad_multipart",
                format!("malformed multipart body: {}", e.body_text()),
            )
        }
    };
    let mut form = Multipart::from_request(req, &()).await.map_err(|e| {
        ApiError::bad_request(
            "bad_multipart",
            format!("malformed multipart body: {}", e.body_text()),
        )
    })?;
    let mut first_file: Option<Bytes> = None;
    while let Some(field) = form.next_field().await.map_err(bad)? {
        let is_image = field.name() == Some("image");
        let is_file = field.file_name().is_some();
        if !is_image && (!is_file || first_file.is_some()) {
            continue;
        }
        let data = field.bytes().await.map_err(bad)?;
        if is_image {
            return Ok(data);
        }
        first_file = Some(data);
    }
    first_file.ok_or_else(|| {
        ApiError::bad_request(
            "no_image_field",
            "the multipart body has no file field: send the image as a field named image",
        )
    })
}

/// An image decoded and ready for the queue.
pub struct Decoded {
    pub image: RgbImage,
    /// The network's input size (the batching key).
    pub key: (usize, usize),
    pub took: Duration,
}

/// Decodes `bytes` as the pipeline loads a file (EXIF orientation, RGB, the pixel limits) and
/// finds its network input size, on the blocking pool (started at once, so that several
/// images decode side by side): 400 for what is not a decodable image, 422 for an image the
/// model's size rule cannot take.
pub fn decode(
    bytes: Bytes,
    limits: ImageLimits,
    predictor: Arc<Predictor>,
) -> impl Future<Output = Result<Decoded, ApiError>> {
    let start = Instant::now();
    let work = move || {
        let image = image_io::load_rgb_from_memory(&bytes, Path::new(BODY_NAME), &limits)
            .map_err(error::from_library)?;
        let key = predictor
            .input_size(image.width() as usize, image.height() as usize)
            .map_err(error::from_library)?;
        Ok((image, key))
    };
    let task = tokio::task::spawn_blocking(work);
    async move {
        let (image, key) =
            task.await.map_err(|e| ApiError::internal(format!("decoding failed: {e}")))??;
        Ok(Decoded { image, key, took: start.elapsed() })
    }
}
