//! depthkit's own routes: `POST /v1/depth`, `GET /v1/models`, the health checks and
//! `/metrics`.
//!
//! `/v1/depth` answers with the bytes `depthkit predict` would write for the image (the same
//! library encoders, in memory) and the metadata in headers, or all of it as JSON.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use depthkit::geometry::{self, CameraSpec, CloudOptions, PixelCamera, PointCloud};
use depthkit::pipeline::DepthMap;
use depthkit::viz::{self, Colormap};
use depthkit::{output, DepthKind, Predictor};
use serde::Deserialize;

use super::batcher::Done;
use super::error::ApiError;
use super::{input, kind_name, AppState, ModelInfo};

/// What `/v1/depth` returns (`?output=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// float32 `[H, W]` `.npy`: the pipeline's `predicted_depth` (`predict`'s `<stem>.npy`).
    Npy,
    /// The pipeline's 8-bit depth PNG (`<stem>.png`).
    Png,
    /// 16-bit PNG with its range in text chunks (`--png16`).
    Png16,
    /// The colour map (`--color`).
    Color,
    /// The image and the colour map side by side (`--side-by-side`).
    SideBySide,
    /// The metadata and the depth as rows of numbers.
    Json,
    /// A point cloud, binary PLY (`--ply`), through the camera the query gives.
    Ply,
}

impl Output {
    const NAMES: &'static str = "npy, png, png16, color, side-by-side, json, ply";

    fn parse(s: Option<&str>) -> Result<Self, ApiError> {
        Ok(match s.unwrap_or("npy") {
            "npy" => Output::Npy,
            "png" => Output::Png,
            "png16" => Output::Png16,
            "color" => Output::Color,
            "side-by-side" => Output::SideBySide,
            "json" => Output::Json,
            "ply" => Output::Ply,
            other => {
                return Err(ApiError::bad_request(
                    "bad_query",
                    format!("output={other}: expected one of {}", Self::NAMES),
                ))
            }
        })
    }
}

/// The query of `/v1/depth`; an unknown parameter is an error, so that a typo is not ignored.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthQuery {
    output: Option<String>,
    colormap: Option<String>,
    // `output=ply`: the camera, the stride and the depth limit, as `predict --ply` takes them.
    #[serde(rename = "fov-x")]
    fov_x: Option<f64>,
    #[serde(rename = "fov-y")]
    fov_y: Option<f64>,
    fx: Option<f64>,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    stride: Option<u32>,
    #[serde(rename = "max-depth")]
    max_depth: Option<f64>,
}

/// What `output=ply` was asked for, checked.
#[derive(Debug, Clone)]
pub struct PlyOptions {
    camera: CameraSpec,
    cloud: CloudOptions,
    /// The depth the metric model saturates at (its sky), if it has one.
    ceiling: Option<f64>,
}

impl DepthQuery {
    /// The point-cloud options: 400 for a camera on another output, a missing, conflicting or
    /// invalid camera, a stride of 0 or a limit that is not a positive number of metres.
    fn ply_options(&self, output: Output) -> Result<Option<PlyOptions>, ApiError> {
        let bad = |m: String| ApiError::bad_request("bad_query", m);
        let given: Vec<&str> = [
            ("fov-x", self.fov_x.is_some()),
            ("fov-y", self.fov_y.is_some()),
            ("fx", self.fx.is_some()),
            ("fy", self.fy.is_some()),
            ("cx", self.cx.is_some()),
            ("cy", self.cy.is_some()),
            ("stride", self.stride.is_some()),
            ("max-depth", self.max_depth.is_some()),
        ]
        .iter()
        .filter_map(|&(name, on)| on.then_some(name))
        .collect();
        if output != Output::Ply {
            if given.is_empty() {
                return Ok(None);
            }
            return Err(bad(format!("{} apply to output=ply only", given.join(", "))));
        }
        let camera = match (self.fx, self.fov_x.is_some() || self.fov_y.is_some()) {
            (Some(_), true) => {
                return Err(bad("give the camera as fx (with fy, cx, cy) or as fov-x / fov-y, \
                                not both"
                    .into()))
            }
            (Some(fx), false) => {
                for (name, v) in [("fx", Some(fx)), ("fy", self.fy)] {
                    if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                        return Err(bad(format!("{name}={v}: a focal length is > 0 pixels")));
                    }
                }
                for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
                    if let Some(v) = v.filter(|v| !v.is_finite()) {
                        return Err(bad(format!("{name}={v}: expected a finite number of pixels")));
                    }
                }
                let camera = PixelCamera::new(fx, self.fy, self.cx, self.cy);
                CameraSpec::Pixels { camera, source: "the query's fx/fy/cx/cy".into() }
            }
            (None, true) => {
                if self.fy.is_some() || self.cx.is_some() || self.cy.is_some() {
                    return Err(bad("fy, cx and cy need fx".into()));
                }
                for (name, v) in [("fov-x", self.fov_x), ("fov-y", self.fov_y)] {
                    if let Some(v) = v.filter(|v| !(*v > 0.0 && *v < 180.0)) {
                        return Err(bad(format!(
                            "{name}={v}: a field of view is in (0, 180) degrees"
                        )));
                    }
                }
                CameraSpec::Fov { x: self.fov_x, y: self.fov_y }
            }
            (None, false) => {
                let m = if self.fy.is_some() || self.cx.is_some() || self.cy.is_some() {
                    "fy, cx and cy need fx"
                } else {
                    "output=ply needs a camera: fov-x=DEG (the horizontal field of view), or \
                     fx=PX with optional fy, cx, cy (pixels of this image)"
                };
                return Err(bad(m.into()));
            }
        };
        let stride = self.stride.unwrap_or(1);
        if stride == 0 {
            return Err(bad("stride=0: keep every N-th pixel, N >= 1".into()));
        }
        if let Some(m) = self.max_depth.filter(|m| !(m.is_finite() && *m > 0.0)) {
            return Err(bad(format!("max-depth={m}: expected a positive number of metres")));
        }
        let cloud =
            CloudOptions { stride: stride as usize, max_depth: self.max_depth.map(|m| m as f32) };
        Ok(Some(PlyOptions { camera, cloud, ceiling: None }))
    }
}

/// `POST /v1/depth`.
pub async fn depth(
    State(state): State<Arc<AppState>>,
    query: Result<Query<DepthQuery>, QueryRejection>,
    req: Request,
) -> Result<Response, ApiError> {
    // Everything that can refuse the request before its body is read; a refusal still reads
    // the body, so that the client gets the answer rather than a reset connection.
    let checks = || {
        let Query(q) = query.map_err(|e| ApiError::bad_request("bad_query", e.body_text()))?;
        let output = Output::parse(q.output.as_deref())?;
        let mut ply = q.ply_options(output)?;
        let cmap = match q.colormap.as_deref() {
            None => Colormap::Spectral,
            Some(name) => name
                .parse::<Colormap>()
                .map_err(|e| ApiError::bad_request("bad_query", format!("colormap={name}: {e}")))?,
        };
        let model = state.model()?;
        if let Some(p) = ply.as_mut() {
            if model.kind == DepthKind::Relative {
                return Err(ApiError::unprocessable(
                    "needs_metric",
                    format!(
                        "output=ply needs metric depth: {} is a relative model (disparity up to \
                         an unknown scale and shift); serve a metric model, or make the cloud \
                         with `depthkit predict --ply --align-to`",
                        model.name
                    ),
                ));
            }
            p.ceiling = model.predictor.depth_ceiling();
        }
        Ok((output, cmap, ply, model, state.admit(1)?))
    };
    let (output, cmap, ply, model, mut admitted) = match checks() {
        Ok(v) => v,
        Err(e) => return Err(input::refuse(req, state.max_body, e).await),
    };
    let bytes = input::image_from_request(req, state.max_body).await?;
    let prediction = state.predict(&mut admitted, bytes).await?;
    let decode = prediction.decode;
    let run = matches!(*model.predictor, Predictor::Run(_));
    let start = Instant::now();
    let name = model.name.clone();
    let source = format!("{} ({})", model.source, model.kind_name());
    let work = move || {
        let ply = ply.map(|p| (p, source));
        encode(output, cmap, ply.as_ref(), run, &name, decode, prediction.done)
    };
    let encoded = tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| ApiError::internal(format!("encoding failed: {e}")))??;
    let timing =
        Timing { decode, queue: encoded.queued, infer: encoded.infer, encode: start.elapsed() };
    let mut response = encoded.body.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(encoded.content_type));
    if let Some(name) = encoded.file_name {
        let disposition = format!("inline; filename=\"{name}\"");
        if let Ok(v) = HeaderValue::from_str(&disposition) {
            headers.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    meta_headers(headers, model, &encoded.meta, &timing);
    Ok(response)
}

/// What the headers and the JSON variant say about a result.
struct Meta {
    width: usize,
    height: usize,
    range: Option<(f32, f32)>,
    kind: &'static str,
    batch_size: usize,
    /// The points of `output=ply`.
    points: Option<usize>,
}

struct Timing {
    decode: Duration,
    queue: Duration,
    infer: Duration,
    encode: Duration,
}

struct Encoded {
    body: Vec<u8>,
    content_type: &'static str,
    file_name: Option<&'static str>,
    meta: Meta,
    queued: Duration,
    infer: Duration,
}

/// The response body for `output`, made by the encoders `depthkit predict` writes files with
/// (`ply`: the options and the model's description for the file's comments).
fn encode(
    output: Output,
    cmap: Colormap,
    ply: Option<&(PlyOptions, String)>,
    run: bool,
    model: &str,
    decode: Duration,
    done: Done,
) -> Result<Encoded, ApiError> {
    let depth = &done.depth;
    let mut meta = Meta {
        width: depth.width,
        height: depth.height,
        range: depth.range(),
        kind: kind_name(depth.kind),
        batch_size: done.batch_size,
        points: None,
    };
    let lib = |e: depthkit::Error| ApiError::internal(format!("encoding failed: {e}"));
    let colored =
        || viz::colorize(&depth.data, depth.width, depth.height, cmap, None, None).map_err(lib);
    let png = "image/png";
    let (body, content_type, file_name) = match output {
        Output::Npy => (output::npy_bytes(depth).map_err(lib)?, "application/x-npy", "depth.npy"),
        Output::Png => {
            (output::gray_png_bytes(&depth.to_gray().map_err(lib)?).map_err(lib)?, png, "depth.png")
        }
        Output::Png16 => (output::png16_bytes(depth).map_err(lib)?, png, "depth_16bit.png"),
        Output::Color => (viz::png_bytes(&colored()?).map_err(lib)?, png, "depth_color.png"),
        Output::SideBySide if run => {
            // A training run: the tutorial's figure, as `predict --side-by-side` draws it.
            let figure = crate::cmd::demo::prediction_figure(&done.image, depth)
                .map_err(|e| ApiError::internal(format!("encoding failed: {e:#}")))?;
            (viz::png_bytes(&figure.render()).map_err(lib)?, png, "depth_side.png")
        }
        Output::SideBySide => {
            // Input | colour map with a white gap, as `predict --side-by-side`.
            let side = viz::side_by_side(&[&done.image, &colored()?], 50);
            (viz::png_bytes(&side).map_err(lib)?, png, "depth_side.png")
        }
        Output::Ply => {
            let (opts, model_source) =
                ply.ok_or_else(|| ApiError::internal("output=ply without its options"))?;
            let (cloud, comments) = point_cloud(&done, opts, model_source)?;
            meta.points = Some(cloud.len());
            (
                geometry::ply_bytes(&cloud, &comments).map_err(lib)?,
                "application/octet-stream",
                "depth.ply",
            )
        }
        Output::Json => {
            let t =
                Timing { decode, queue: done.queued, infer: done.infer, encode: Duration::ZERO };
            (json_body(&meta, model, &t, depth)?, "application/json", "")
        }
    };
    let file_name = (!file_name.is_empty()).then_some(file_name);
    Ok(Encoded { body, content_type, file_name, meta, queued: done.queued, infer: done.infer })
}

/// The cloud `predict --ply` makes: metric depth through the camera, every `stride`-th pixel,
/// without the pixels where a metric model saturates (the sky) or beyond `max-depth`.
fn point_cloud(
    done: &Done,
    opts: &PlyOptions,
    model_source: &str,
) -> Result<(PointCloud, Vec<String>), ApiError> {
    let depth = &done.depth;
    let (w, h) = (done.image.width(), done.image.height());
    let camera = opts
        .camera
        .resolve(std::path::Path::new("request body"), w, h)
        .map_err(|e| ApiError::bad_request("bad_query", format!("the camera: {e}")))?;
    let mut z = depth.data.clone();
    if let (Some(ceiling), DepthKind::Metric) = (opts.ceiling, depth.kind) {
        // The sigmoid head saturates at max_depth for the sky: no surface there.
        let sky = (0.99 * ceiling) as f32;
        z.iter_mut().filter(|v| **v > sky).for_each(|v| *v = f32::INFINITY);
    }
    let cloud = geometry::unproject(&z, &done.image, &camera.intrinsics, &opts.cloud)
        .map_err(|e| ApiError::internal(format!("point cloud: {e}")))?;
    let i = &camera.intrinsics;
    let comments = vec![
        "frame: camera, x right, y down, z forward (OpenCV, COLMAP); units: metres".into(),
        format!(
            "intrinsics: fx {} fy {} cx {} cy {} for {}x{} (the centre of the top-left pixel is \
             0,0)",
            i.fx, i.fy, i.cx, i.cy, i.width, i.height
        ),
        format!("camera: {}", camera.source),
        format!("model: {model_source}"),
        format!(
            "pixels: every {} kept{}",
            opts.cloud.stride,
            opts.cloud.max_depth.map(|m| format!(", up to {m} m")).unwrap_or_default()
        ),
    ];
    Ok((cloud, comments))
}

/// `{"model", "width", "height", "kind", "min", "max", "batch_size", "timing_ms", "depth":
/// [[row], ...]}`, the rows written one by one (a large map as a JSON tree would take many
/// times its size). The timing stops before encoding.
fn json_body(meta: &Meta, model: &str, t: &Timing, depth: &DepthMap) -> Result<Vec<u8>, ApiError> {
    let ms = |d: Duration| d.as_secs_f64() * 1000.0;
    let head = serde_json::json!({
        "model": model,
        "width": meta.width,
        "height": meta.height,
        "kind": meta.kind,
        "min": meta.range.map(|r| r.0),
        "max": meta.range.map(|r| r.1),
        "batch_size": meta.batch_size,
        "timing_ms": { "decode": ms(t.decode), "queue": ms(t.queue), "infer": ms(t.infer) },
    });
    let mut out = serde_json::to_vec(&head).map_err(|e| ApiError::internal(e.to_string()))?;
    out.pop(); // the closing brace; the depth rows follow
    out.extend_from_slice(b",\"depth\":[");
    for (i, row) in depth.data.chunks(depth.width.max(1)).enumerate() {
        if i > 0 {
            out.push(b',');
        }
        serde_json::to_writer(&mut out, row).map_err(|e| ApiError::internal(e.to_string()))?;
    }
    out.extend_from_slice(b"]}");
    Ok(out)
}

fn meta_headers(headers: &mut HeaderMap, model: &ModelInfo, meta: &Meta, t: &Timing) {
    let ms = |d: Duration| d.as_secs_f64() * 1000.0;
    let mut put = |name: &'static str, value: String| {
        if let Ok(v) = HeaderValue::from_str(&value) {
            headers.insert(HeaderName::from_static(name), v);
        }
    };
    put("x-depthkit-model", model.name.clone());
    put("x-depthkit-kind", meta.kind.to_string());
    put("x-depthkit-size", format!("{}x{}", meta.width, meta.height));
    if let Some((lo, hi)) = meta.range {
        put("x-depthkit-min", lo.to_string());
        put("x-depthkit-max", hi.to_string());
    }
    put("x-depthkit-batch-size", meta.batch_size.to_string());
    if let Some(n) = meta.points {
        put("x-depthkit-points", n.to_string());
    }
    put(
        "server-timing",
        format!(
            "decode;dur={:.2}, queue;dur={:.2}, infer;dur={:.2}, encode;dur={:.2}",
            ms(t.decode),
            ms(t.queue),
            ms(t.infer),
            ms(t.encode)
        ),
    );
}

/// `GET /v1/models`.
pub async fn models(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    let model = state.model().ok();
    Json(serde_json::json!({
        "models": [{
            "name": state.model_name,
            "ready": model.is_some(),
            "source": model.map(|m| m.source.clone()),
            "kind": model.map(|m| m.kind_name()),
            "loaded_in_s": model.map(|m| m.loaded_in.as_secs_f64()),
            "max_batch": state.max_batch,
            "max_body_bytes": state.max_body,
            "max_image_pixels": state.limits.max_pixels,
            "outputs": ["npy", "png", "png16", "color", "side-by-side", "json", "ply"],
        }]
    }))
}

/// `GET /healthz`: the process answers.
pub async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

/// `GET /readyz`: 200 once the model is loaded, 503 before.
pub async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let ready = state.metrics.ready.load(Ordering::Relaxed);
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(serde_json::json!({ "ready": ready, "model": state.model_name }))).into_response()
}

/// `GET /metrics`.
pub async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let content_type = "text/plain; version=0.0.4; charset=utf-8";
    ([(header::CONTENT_TYPE, content_type)], state.metrics.render()).into_response()
}
