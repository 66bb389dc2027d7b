//! The Open Inference Protocol (KServe v2, Triton's HTTP/REST API), so that KServe, Triton and
//! Ray Serve clients can call depthkit unchanged.
//!
//! The model takes one BYTES input, `image`, of shape `[N]`: N encoded images (PNG, JPEG, ...)
//! of one size; it gives one FP32 output, `predicted_depth`, of shape `[N, H, W]`. In JSON a
//! BYTES element is the image in base64; with the binary tensor data extension
//! (`Inference-Header-Content-Length`) the elements follow the JSON header raw, each behind
//! its length as 4 little-endian bytes, and the output can come back raw the same way.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::Engine as _;
use serde::Deserialize;
use serde_json::{json, Map, Value};

use super::error::ApiError;
use super::{input, AppState};

/// The input's name.
pub const INPUT: &str = "image";
/// The output's name (the transformers pipeline's).
pub const OUTPUT: &str = "predicted_depth";
/// The binary tensor data extension's header: the length of the JSON part of a body.
const HEADER_LENGTH: &str = "inference-header-content-length";
/// Standard base64, with or without its `=` padding.
const BASE64: base64::engine::GeneralPurpose = base64::engine::GeneralPurpose::new(
    &base64::alphabet::STANDARD,
    base64::engine::GeneralPurposeConfig::new()
        .with_decode_padding_mode(base64::engine::DecodePaddingMode::Indifferent),
);
/// The only version of the model.
const VERSION: &str = "1";

fn v2(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
    ApiError::new(status, code, message).v2()
}

fn bad(message: impl Into<String>) -> ApiError {
    v2(StatusCode::BAD_REQUEST, "bad_request", message)
}

/// 404 unless `name` (and `version`, when given) is the served model.
fn check_model(state: &AppState, name: &str, version: Option<&str>) -> Result<(), ApiError> {
    if name != state.model_name {
        return Err(v2(
            StatusCode::NOT_FOUND,
            "unknown_model",
            format!("unknown model {name:?}; this server serves {:?}", state.model_name),
        ));
    }
    if let Some(v) = version.filter(|v| *v != VERSION) {
        return Err(v2(
            StatusCode::NOT_FOUND,
            "unknown_version",
            format!("model {name:?} has no version {v:?}; its only version is {VERSION}"),
        ));
    }
    Ok(())
}

/// `GET /v2`: the server's metadata.
pub async fn server_metadata() -> Json<Value> {
    Json(json!({
        "name": "depthkit",
        "version": env!("CARGO_PKG_VERSION"),
        "extensions": ["binary_tensor_data"],
    }))
}

/// `GET /v2/health/live`.
pub async fn live() -> Json<Value> {
    Json(json!({ "live": true }))
}

/// `GET /v2/health/ready`: 200 once the model is loaded.
pub async fn ready(State(state): State<Arc<AppState>>) -> Response {
    let ready = state.model().is_ok();
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(json!({ "ready": ready }))).into_response()
}

/// `GET /v2/models/{name}`: the model's metadata.
pub async fn model_metadata(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Json<Value>, ApiError> {
    metadata(&state, &name, None)
}

/// `GET /v2/models/{name}/versions/{version}`.
pub async fn version_metadata(
    State(state): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    metadata(&state, &name, Some(&version))
}

fn metadata(state: &AppState, name: &str, version: Option<&str>) -> Result<Json<Value>, ApiError> {
    check_model(state, name, version)?;
    let model = state.model().ok();
    Ok(Json(json!({
        "name": state.model_name,
        "versions": [VERSION],
        "platform": "depthkit",
        "inputs": [{ "name": INPUT, "datatype": "BYTES", "shape": [-1] }],
        "outputs": [{ "name": OUTPUT, "datatype": "FP32", "shape": [-1, -1, -1] }],
        "parameters": {
            "source": model.map(|m| m.source.clone()),
            "kind": model.map(|m| m.kind_name()),
            "max_batch": state.max_batch,
        },
    })))
}

/// `GET /v2/models/{name}/ready`.
pub async fn model_ready(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    readiness(&state, &name, None)
}

/// `GET /v2/models/{name}/versions/{version}/ready`.
pub async fn version_ready(
    State(state): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    readiness(&state, &name, Some(&version))
}

fn readiness(state: &AppState, name: &str, version: Option<&str>) -> Result<Response, ApiError> {
    check_model(state, name, version)?;
    let ready = state.model().is_ok();
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    Ok((status, Json(json!({ "name": name, "ready": ready }))).into_response())
}

#[derive(Debug, Deserialize)]
struct InferRequest {
    id: Option<String>,
    #[serde(default)]
    parameters: Map<String, Value>,
    inputs: Vec<InputTensor>,
    outputs: Option<Vec<RequestedOutput>>,
}

#[derive(Debug, Deserialize)]
struct InputTensor {
    name: String,
    shape: Vec<i64>,
    datatype: String,
    #[serde(default)]
    parameters: Map<String, Value>,
    data: Option<Value>,
}

#[derive(Debug, Deserialize)]
struct RequestedOutput {
    name: String,
    #[serde(default)]
    parameters: Map<String, Value>,
}

/// `POST /v2/models/{name}/infer`.
pub async fn infer(
    State(state): State<Arc<AppState>>,
    Path(name): Path<String>,
    req: Request,
) -> Result<Response, ApiError> {
    infer_model(state, &name, None, req).await
}

/// `POST /v2/models/{name}/versions/{version}/infer`.
pub async fn version_infer(
    State(state): State<Arc<AppState>>,
    Path((name, version)): Path<(String, String)>,
    req: Request,
) -> Result<Response, ApiError> {
    infer_model(state, &name, Some(&version), req).await
}

async fn infer_model(
    state: Arc<AppState>,
    name: &str,
    version: Option<&str>,
    req: Request,
) -> Result<Response, ApiError> {
    // Refusals before the body is read still read it (see `input::refuse`).
    let checked = (|| {
        check_model(&state, name, version)?;
        state.model().map_err(ApiError::v2)?;
        let admitted = state.admit(1).map_err(ApiError::v2)?;
        let header_len = match req.headers().get(HEADER_LENGTH) {
            None => None,
            Some(v) => Some(
                v.to_str()
                    .ok()
                    .and_then(|s| s.trim().parse::<usize>().ok())
                    .ok_or_else(|| bad("Inference-Header-Content-Length is not a number"))?,
            ),
        };
        Ok((admitted, header_len))
    })();
    let (mut admitted, header_len) = match checked {
        Ok(v) => v,
        Err(e) => return Err(input::refuse(req, state.max_body, e).await),
    };
    if let Err(e) = input::check_headers(req.headers(), state.max_body) {
        return Err(input::refuse_declared(req, state.max_body, e.v2()).await);
    }
    let body =
        input::read_body(req.into_body(), state.max_body, None).await.map_err(ApiError::v2)?;
    let (head, binary) = match header_len {
        Some(n) if n > body.len() => {
            return Err(bad(format!(
                "Inference-Header-Content-Length {n} is more than the body's {} bytes",
                body.len()
            )))
        }
        Some(n) => (body.slice(..n), body.slice(n..)),
        None => (body.clone(), Bytes::new()),
    };
    let request: InferRequest = serde_json::from_slice(&head).map_err(|e| {
        bad(format!("the inference request is not valid JSON for the protocol: {e}"))
    })?;
    let images = input_images(&request, &binary)?;
    let binary_out = wants_binary(&request)?;
    if images.len() > 1 {
        state.grow(&mut admitted, images.len() - 1).map_err(ApiError::v2)?;
    }

    // Every image is decoded, then queued, before any result is awaited, so that they can
    // share a batch; the futures live in this handler, so a client that leaves cancels them.
    let decoding: Vec<_> = images
        .into_iter()
        .map(|b| state.decode(b))
        .collect::<Result<_, _>>()
        .map_err(ApiError::v2)?;
    let mut decoded = Vec::with_capacity(decoding.len());
    for d in decoding {
        decoded.push(d.await.map_err(ApiError::v2)?);
    }
    let (w, h) = decoded[0].image.dimensions();
    if decoded.iter().any(|d| d.image.dimensions() != (w, h)) {
        return Err(bad(
            "the images of one request must have the same size (the output is [N, H, W])",
        ));
    }
    let (w, h) = (w as usize, h as usize);
    let queued: Vec<_> = decoded
        .into_iter()
        .map(|d| state.submit(&mut admitted, d))
        .collect::<Result<_, _>>()
        .map_err(ApiError::v2)?;
    let mut maps = Vec::with_capacity(queued.len());
    for result in queued {
        maps.push(result.await.map_err(ApiError::v2)?.depth);
    }
    respond(&state, request.id, &maps, [maps.len(), h, w], binary_out)
}

/// The encoded images of the request's one input.
fn input_images(request: &InferRequest, binary: &Bytes) -> Result<Vec<Bytes>, ApiError> {
    let [input] = request.inputs.as_slice() else {
        return Err(bad(format!(
            "{} inputs given; this model takes one, a BYTES tensor named {INPUT}",
            request.inputs.len()
        )));
    };
    if input.name != INPUT {
        return Err(bad(format!(
            "unknown input {:?}; this model's input is named {INPUT}",
            input.name
        )));
    }
    if input.datatype != "BYTES" {
        return Err(bad(format!(
            "input {INPUT} has datatype {}; it is BYTES (encoded images)",
            input.datatype
        )));
    }
    if input.shape.iter().any(|&d| d < 0) {
        return Err(bad(format!("input {INPUT} has shape {:?}; dimensions are >= 0", input.shape)));
    }
    let count: usize = input.shape.iter().map(|&d| d as usize).product();
    let images = match input.parameters.get("binary_data_size") {
        Some(size) => {
            let size =
                size.as_u64().ok_or_else(|| bad("binary_data_size is not a number"))? as usize;
            if size != binary.len() {
                return Err(bad(format!(
                    "input {INPUT} declares {size} bytes of binary data; the body holds {}",
                    binary.len()
                )));
            }
            split_bytes(binary)?
        }
        None => {
            if !binary.is_empty() {
                return Err(bad(
                    "binary data follows the JSON header, but no input declares binary_data_size",
                ));
            }
            let data =
                input.data.as_ref().ok_or_else(|| bad(format!("input {INPUT} has no data")))?;
            let mut strings = Vec::new();
            flatten_strings(data, &mut strings)?;
            strings
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    BASE64.decode(s).map(Bytes::from).map_err(
                        |e| bad(format!("element {i} of input {INPUT} is not base64 (in JSON each image is base64): {e}")),
                    )
                })
                .collect::<Result<_, _>>()?
        }
    };
    if images.len() != count {
        return Err(bad(format!(
            "input {INPUT} has shape {:?} ({count} elements) but holds {} images",
            input.shape,
            images.len()
        )));
    }
    if images.is_empty() {
        return Err(bad(format!("input {INPUT} holds no image")));
    }
    Ok(images)
}

/// The elements of a binary BYTES tensor: each is a 4-byte little-endian length, then that
/// many bytes.
fn split_bytes(data: &Bytes) -> Result<Vec<Bytes>, ApiError> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < data.len() {
        let Some(len) = data.get(at..at + 4) else {
            return Err(bad("binary BYTES data ends inside an element's 4-byte length"));
        };
        let len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
        at += 4;
        if len > data.len() - at {
            return Err(bad(format!(
                "binary BYTES element {} claims {len} bytes; {} remain",
                out.len(),
                data.len() - at
            )));
        }
        out.push(data.slice(at..at + len));
        at += len;
    }
    Ok(out)
}

fn flatten_strings<'a>(v: &'a Value, out: &mut Vec<&'a str>) -> Result<(), ApiError> {
    match v {
        Value::String(s) => out.push(s),
        Value::Array(items) => {
            for item in items {
                flatten_strings(item, out)?;
            }
        }
        _ => {
            return Err(bad(format!(
                "input {INPUT}'s data holds a non-string; each image is a base64 string"
            )))
        }
    }
    Ok(())
}

/// Whether the output goes back as binary data: the output's `binary_data` parameter, else the
/// request's `binary_data_output`, else JSON.
fn wants_binary(request: &InferRequest) -> Result<bool, ApiError> {
    let flag = |m: &Map<String, Value>, key: &str| m.get(key).and_then(Value::as_bool);
    let default = flag(&request.parameters, "binary_data_output").unwrap_or(false);
    let Some(outputs) = &request.outputs else { return Ok(default) };
    let mut binary = default;
    for o in outputs {
        if o.name != OUTPUT {
            return Err(bad(format!(
                "unknown output {:?}; this model's output is {OUTPUT}",
                o.name
            )));
        }
        binary = flag(&o.parameters, "binary_data").unwrap_or(default);
    }
    Ok(binary)
}

fn respond(
    state: &AppState,
    id: Option<String>,
    maps: &[depthkit::pipeline::DepthMap],
    shape: [usize; 3],
    binary: bool,
) -> Result<Response, ApiError> {
    let bytes = shape.iter().product::<usize>() * 4;
    let mut output = json!({ "name": OUTPUT, "datatype": "FP32", "shape": shape });
    if binary {
        output["parameters"] = json!({ "binary_data_size": bytes });
    }
    let mut head =
        json!({ "model_name": state.model_name, "model_version": VERSION, "outputs": [output] });
    if let Some(id) = id {
        head["id"] = Value::String(id);
    }
    let json_err = |e: serde_json::Error| ApiError::internal(e.to_string()).v2();
    let mut body = serde_json::to_vec(&head).map_err(json_err)?;
    if binary {
        let header_len = body.len();
        body.reserve(bytes);
        for m in maps {
            for v in &m.data {
                body.extend_from_slice(&v.to_le_bytes());
            }
        }
        let mut response = body.into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/octet-stream"));
        headers.insert(HEADER_LENGTH, HeaderValue::from(header_len));
        return Ok(response);
    }
    // `"data"` spliced into the one output object, written number by number.
    let tail = b"}]}";
    if !body.ends_with(tail) {
        return Err(ApiError::internal("unexpected response layout").v2());
    }
    let _ = body.split_off(body.len() - tail.len());
    body.extend_from_slice(b",\"data\":[");
    let mut first = true;
    for m in maps {
        for chunk in m.data.chunks(4096) {
            let mut text = serde_json::to_vec(chunk).map_err(json_err)?;
            text.pop();
            text.remove(0);
            if text.is_empty() {
                continue;
            }
            if !first {
                body.push(b',');
            }
            first = false;
            body.extend_from_slice(&text);
        }
    }
    body.extend_from_slice(b"]");
    body.extend_from_slice(tail);
    let mut response = body.into_response();
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
    Ok(response)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_bytes_elements() {
        let mut data = Vec::new();
        for item in [&b"abc"[..], b"", b"xy"] {
            data.extend_from_slice(&(item.len() as u32).to_le_bytes());
            data.extend_from_slice(item);
        }
        let items = split_bytes(&Bytes::from(data.clone())).unwrap();
        assert_eq!(items, [&b"abc"[..], b"", b"xy"]);
        data.truncate(data.len() - 1);
        assert!(split_bytes(&Bytes::from(data)).is_err());
        assert!(split_bytes(&Bytes::from_static(&[1, 0])).is_err());
    }

    #[test]
    fn binary_output_choice() {
        let parse = |s: &str| serde_json::from_str::<InferRequest>(s).unwrap();
        let none = r#"{"inputs": []}"#;
        assert!(!wants_binary(&parse(none)).unwrap());
        let all = r#"{"inputs": [], "parameters": {"binary_data_output": true}}"#;
        assert!(wants_binary(&parse(all)).unwrap());
        let one = r#"{"inputs": [], "outputs": [{"name": "predicted_depth", "parameters": {"binary_data": true}}]}"#;
        assert!(wants_binary(&parse(one)).unwrap());
        let other = r#"{"inputs": [], "outputs": [{"name": "depth"}]}"#;
        assert!(wants_binary(&parse(other)).is_err());
    }
}
