//! What a refused or failed request gets back: a status and a JSON error that names the problem.
//!
//! The `/v1` routes answer `{"error": {"code": "...", "message": "..."}}`; the Open Inference
//! Protocol routes answer `{"error": "..."}`, the shape its clients read.

use std::time::Duration;

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

/// Which error shape the route speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// `{"error": {"code", "message"}}`.
    V1,
    /// `{"error": "message"}` (KServe / Triton).
    V2,
}

/// A request that gets no result: the status, a stable machine-readable code and a message.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    /// For 429 and 503: when to try again.
    pub retry_after: Option<Duration>,
    pub dialect: Dialect,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self { status, code, message: message.into(), retry_after: None, dialect: Dialect::V1 }
    }

    /// 400: the request cannot be read (not an image, truncated, malformed protocol JSON).
    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }

    /// 422: a well-formed image the model cannot take (too elongated for its size rule).
    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, code, message)
    }

    /// 500: our failure, not the client's.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }

    /// 503 with a `Retry-After`: the model is not loaded yet, or the server is stopping.
    pub fn unavailable(code: &'static str, message: impl Into<String>, retry: Duration) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, code, message).retry_after(retry)
    }

    pub fn retry_after(mut self, after: Duration) -> Self {
        self.retry_after = Some(after);
        self
    }

    /// The same error in the Open Inference Protocol's shape.
    pub fn v2(mut self) -> Self {
        self.dialect = Dialect::V2;
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = match self.dialect {
            Dialect::V1 => serde_json::json!({
                "error": { "code": self.code, "message": self.message }
            }),
            Dialect::V2 => serde_json::json!({ "error": self.message }),
        };
        let mut response = (self.status, Json(body)).into_response();
        if let Some(after) = self.retry_after {
            // Whole seconds, at least one (RFC 9110 allows no fractions).
            let secs = after.as_secs_f64().ceil().max(1.0) as u64;
            if let Ok(v) = HeaderValue::from_str(&secs.to_string()) {
                response.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        if self.status == StatusCode::UNAUTHORIZED {
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// The error for an image the library refused: decoding problems are the client's data (400),
/// a decodable image the size rule cannot take is 422.
pub fn from_library(err: depthkit::Error) -> ApiError {
    match err {
        depthkit::Error::Image { message, .. } => ApiError::bad_request("invalid_image", message),
        depthkit::Error::BadInput(message) => ApiError::unprocessable("unsupported_image", message),
        other => ApiError::internal(other.to_string()),
    }
}
