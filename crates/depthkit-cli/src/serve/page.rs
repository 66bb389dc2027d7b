//! The web page at `GET /` and its assets, compiled into the binary: the page works with no
//! internet, and nothing is read from the file system at run time.
//!
//! `page/` holds the page (`index.html`, `style.css`, `app.js`, `viewer3d.js`) and three.js,
//! vendored unmodified from the npm package with its licence (`page/vendor/three-*/`).
//! `colormaps.json` is made from the library's tables, so that the page colours depth exactly as
//! `?output=color` does.
//!
//! Caching: the page's own files are revalidated on every load (`no-cache` with an `ETag`, 304
//! when unchanged), so that a new binary's page is seen at once; three.js lives under a versioned
//! URL and may be kept for a year (`immutable`).

use std::sync::OnceLock;

use axum::extract::Path;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use depthkit::viz::Colormap;

use super::error::ApiError;

/// The vendored three.js (`page/vendor/three-<version>/`, `/assets/three-<version>/`); the
/// `three!` macro, `index.html` and `viewer3d.js` spell it too (a test checks that they agree).
#[cfg(test)]
const THREE_VERSION: &str = "0.187.0";

macro_rules! three {
    ($file:literal) => {
        include_bytes!(concat!("page/vendor/three-0.187.0/", $file))
    };
}

/// One file the page needs.
struct Asset {
    /// The path under `/assets/` (`""` for the page itself).
    name: &'static str,
    bytes: &'static [u8],
    content_type: &'static str,
    /// A versioned URL that never changes content.
    immutable: bool,
}

const JS: &str = "text/javascript; charset=utf-8";

const ASSETS: &[Asset] = &[
    Asset {
        name: "",
        bytes: include_bytes!("page/index.html"),
        content_type: "text/html; charset=utf-8",
        immutable: false,
    },
    Asset {
        name: "style.css",
        bytes: include_bytes!("page/style.css"),
        content_type: "text/css; charset=utf-8",
        immutable: false,
    },
    Asset {
        name: "app.js",
        bytes: include_bytes!("page/app.js"),
        content_type: JS,
        immutable: false,
    },
    Asset {
        name: "viewer3d.js",
        bytes: include_bytes!("page/viewer3d.js"),
        content_type: JS,
        immutable: false,
    },
    Asset {
        name: "favicon.svg",
        bytes: include_bytes!("page/favicon.svg"),
        content_type: "image/svg+xml",
        immutable: false,
    },
    Asset {
        name: "three-0.187.0/three.module.js",
        bytes: three!("three.module.js"),
        content_type: JS,
        immutable: true,
    },
    Asset {
        name: "three-0.187.0/three.core.js",
        bytes: three!("three.core.js"),
        content_type: JS,
        immutable: true,
    },
    Asset {
        name: "three-0.187.0/OrbitControls.js",
        bytes: three!("OrbitControls.js"),
        content_type: JS,
        immutable: true,
    },
    Asset {
        name: "three-0.187.0/LICENSE",
        bytes: three!("LICENSE"),
        content_type: "text/plain; charset=utf-8",
        immutable: true,
    },
];

/// `{"default": "spectral", "colormaps": [{"name", "label", "lut": [r, g, b, ...]}]}`: the
/// library's 256-entry tables, in `Colormap::ALL`'s order.
fn colormaps_json() -> &'static [u8] {
    static JSON: OnceLock<Vec<u8>> = OnceLock::new();
    JSON.get_or_init(|| {
        let maps: Vec<serde_json::Value> = Colormap::ALL
            .iter()
            .map(|c| {
                let lut: Vec<u8> = c.lut().iter().flatten().copied().collect();
                serde_json::json!({ "name": c.name(), "label": c.matplotlib_name(), "lut": lut })
            })
            .collect();
        let doc = serde_json::json!({ "default": Colormap::default().name(), "colormaps": maps });
        doc.to_string().into_bytes()
    })
}

/// FNV-1a of the bytes, as a quoted strong entity tag.
fn etag(bytes: &[u8]) -> String {
    let h = bytes
        .iter()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    format!("\"{h:016x}\"")
}

/// The entity tags of `ASSETS` and of `colormaps.json`, computed once.
fn etags() -> &'static (Vec<String>, String) {
    static TAGS: OnceLock<(Vec<String>, String)> = OnceLock::new();
    TAGS.get_or_init(|| (ASSETS.iter().map(|a| etag(a.bytes)).collect(), etag(colormaps_json())))
}

/// The answer for one asset: 304 when the client's `If-None-Match` names its tag.
fn answer(
    headers: &HeaderMap,
    bytes: &'static [u8],
    content_type: &'static str,
    tag: &str,
    immutable: bool,
) -> Response {
    let cache = if immutable { "public, max-age=31536000, immutable" } else { "no-cache" };
    let matches = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == tag || t.trim() == "*"));
    let mut response =
        if matches { StatusCode::NOT_MODIFIED.into_response() } else { bytes.into_response() };
    let h = response.headers_mut();
    if !matches {
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    }
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    if let Ok(v) = HeaderValue::from_str(tag) {
        h.insert(header::ETAG, v);
    }
    response
}

/// `GET /`: the page.
pub async fn index(headers: HeaderMap) -> Response {
    let page = &ASSETS[0];
    let mut response = answer(&headers, page.bytes, page.content_type, &etags().0[0], false);
    // The page is not meant to be framed by another site.
    let h = response.headers_mut();
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    response
}

/// `GET /assets/{*name}`: the page's files; 404 for any other name (no path reaches a file).
pub async fn asset(Path(name): Path<String>, headers: HeaderMap) -> Result<Response, ApiError> {
    if name == "colormaps.json" {
        let json = "application/json";
        return Ok(answer(&headers, colormaps_json(), json, &etags().1, false));
    }
    let found = ASSETS.iter().enumerate().find(|(_, a)| !a.name.is_empty() && a.name == name);
    match found {
        Some((i, a)) => Ok(answer(&headers, a.bytes, a.content_type, &etags().0[i], a.immutable)),
        None => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no asset /assets/{name}"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_names_the_vendored_version() {
        let page = std::str::from_utf8(ASSETS[0].bytes).unwrap();
        let dir = format!("/assets/three-{THREE_VERSION}/");
        assert!(page.contains(&format!("{dir}three.module.js")), "index.html's import map");
        let viewer = std::str::from_utf8(ASSETS[3].bytes).unwrap();
        assert!(viewer.contains(&format!("{dir}OrbitControls.js")), "viewer3d.js's import");
        for a in ASSETS.iter().filter(|a| a.immutable) {
            assert!(a.name.starts_with(&dir[8..]), "{} is not under {dir}", a.name);
        }
    }

    #[test]
    fn colormaps_are_the_librarys() {
        let j: serde_json::Value = serde_json::from_slice(colormaps_json()).unwrap();
        assert_eq!(j["default"], "spectral");
        let maps = j["colormaps"].as_array().unwrap();
        assert_eq!(maps.len(), Colormap::ALL.len());
        let turbo = maps.iter().find(|m| m["name"] == "turbo").unwrap();
        let lut = turbo["lut"].as_array().unwrap();
        assert_eq!(lut.len(), 768);
        let last = Colormap::Turbo.lut()[255];
        assert_eq!(lut[765..].iter().map(|v| v.as_u64().unwrap() as u8).collect::<Vec<_>>(), last);
    }
}
