//! The page at `GET /`: its assets over HTTP (types, caching, the key), and the page itself in
//! a real browser: headless Chromium (the Debian package, `scripts/dev/install-test-packages.sh`)
//! driven by Playwright (`tests/python/page_check.py`), against the real binary on 127.0.0.1.

#[macro_use]
mod common;

use std::path::{Path, PathBuf};

use common::http::{self, get};
use common::python;
use common::server::{fast_model, fixture_image, Server};

/// The browser: `$SERVE_PAGE_CHROMIUM`, else the Debian package's binary, which
/// `scripts/dev/install-test-packages.sh` installs first when it is missing (as root on Debian), so
/// that `cargo test --workspace` on a fresh machine needs no step of its own.
fn chromium() -> PathBuf {
    let path =
        std::env::var_os("SERVE_PAGE_CHROMIUM").map_or("/usr/bin/chromium".into(), PathBuf::from);
    if !path.is_file() && std::env::var_os("SERVE_PAGE_CHROMIUM").is_none() {
        let script = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../scripts/dev/install-test-packages.sh");
        // One installer at a time: the page tests run in parallel.
        let lock = std::fs::File::create(
            PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(".chromium-lock"),
        )
        .expect("create the Chromium install lock");
        lock.lock().expect("lock the Chromium install");
        if !path.is_file() {
            let status = std::process::Command::new("bash").arg(&script).status();
            assert!(
                status.as_ref().is_ok_and(|s| s.success()),
                "{} failed ({status:?}); install Chromium yourself or set SERVE_PAGE_CHROMIUM",
                script.display()
            );
        }
    }
    assert!(
        path.is_file(),
        "{} not found: the page test needs Chromium. Install it with \
         `sudo scripts/dev/install-test-packages.sh` (Debian's chromium package; .ci/run does this), \
         or point SERVE_PAGE_CHROMIUM at a Chromium binary.",
        path.display()
    );
    path
}

fn rgb(png: &[u8]) -> image::RgbImage {
    image::load_from_memory(png).expect("a PNG").to_rgb8()
}

/// How many distinct colours an image has (a blank or flat panel has one or two).
fn colours(img: &image::RgbImage) -> usize {
    let mut seen: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    seen.sort_unstable();
    seen.dedup();
    seen.len()
}

#[test]
fn assets_have_their_types_and_cache_rules() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, "page-key-0123456789abcdef\n").unwrap();
    let s = Server::start(args!["--model", model, "--api-key-file", key_file]);
    for (path, content_type, cache) in [
        ("/", "text/html; charset=utf-8", "no-cache"),
        ("/assets/app.js", "text/javascript; charset=utf-8", "no-cache"),
        ("/assets/viewer3d.js", "text/javascript; charset=utf-8", "no-cache"),
        ("/assets/style.css", "text/css; charset=utf-8", "no-cache"),
        ("/assets/colormaps.json", "application/json", "no-cache"),
        ("/assets/favicon.svg", "image/svg+xml", "no-cache"),
        (
            "/assets/three-0.187.0/three.module.js",
            "text/javascript; charset=utf-8",
            "public, max-age=31536000, immutable",
        ),
        (
            "/assets/three-0.187.0/OrbitControls.js",
            "text/javascript; charset=utf-8",
            "public, max-age=31536000, immutable",
        ),
        (
            "/assets/three-0.187.0/LICENSE",
            "text/plain; charset=utf-8",
            "public, max-age=31536000, immutable",
        ),
    ] {
        // No key needed: the page and its files hold no data.
        let r = get(&s.addr, path);
        assert_eq!(r.status, 200, "{path}: {}", r.text());
        assert_eq!(r.header("content-type"), Some(content_type), "{path}");
        assert_eq!(r.header("cache-control"), Some(cache), "{path}");
        assert_eq!(r.header("x-content-type-options"), Some("nosniff"), "{path}");
        assert!(!r.body.is_empty(), "{path}");
        // Revalidation: the same tag answers 304 with no body.
        let tag = r.header("etag").unwrap_or_else(|| panic!("{path}: no ETag")).to_string();
        let again = http::request(&s.addr, "GET", path, &[("If-None-Match", &tag)], &[]).unwrap();
        assert_eq!(again.status, 304, "{path}");
        assert!(again.body.is_empty(), "{path}");
        let other =
            http::request(&s.addr, "GET", path, &[("If-None-Match", "\"other\"")], &[]).unwrap();
        assert_eq!(other.status, 200, "{path}");
    }
    let page = get(&s.addr, "/").text();
    assert!(page.contains("/assets/three-0.187.0/three.module.js"), "the import map");
    assert!(get(&s.addr, "/assets/three-0.187.0/LICENSE").text().contains("MIT License"));
    // Nothing else is under /assets, and no path reaches the file system.
    for path in
        ["/assets/nope.js", "/assets/../Cargo.toml", "/assets/%2e%2e/Cargo.toml", "/assets/"]
    {
        let r = get(&s.addr, path);
        assert_eq!(r.status, 404, "{path}: {}", r.text());
    }
    // The API still wants the key.
    assert_eq!(get(&s.addr, "/v1/models").status, 401);
}

#[test]
fn the_page_in_chromium_shows_the_depth_value_under_the_cursor() {
    let chromium = chromium();
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let key = "page-key-0123456789abcdef";
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, format!("{key}\n")).unwrap();
    let photo = dir.path().join("photo.png");
    std::fs::write(&photo, fixture_image("rgb_640x480.png")).unwrap();
    let s = Server::start(args!["--model", model, "--api-key-file", key_file]);

    // What the API gives for the photo, to check the page against.
    let bearer = format!("Bearer {key}");
    let depth_of = |output: &str| {
        let headers = [("Content-Type", "image/png"), ("Authorization", bearer.as_str())];
        let bytes = std::fs::read(&photo).unwrap();
        let r =
            http::request(&s.addr, "POST", &format!("/v1/depth?output={output}"), &headers, &bytes)
                .unwrap();
        assert_eq!(r.status, 200, "{output}: {}", r.text());
        r.body
    };
    let npy_bytes = depth_of("npy");
    let npy = depthkit::npy::parse_npy(&npy_bytes).unwrap();
    assert_eq!(npy.shape, [480, 640]);
    let color = rgb(&depth_of("color"));
    let png16 = depth_of("png16");

    // The screenshots stay in the target folder, for a person to look at.
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("serve_page");
    let _ = std::fs::remove_dir_all(&shots);
    std::fs::create_dir_all(&shots).unwrap();
    let url = format!("http://{}/", s.addr);
    let (x, y) = (100usize, 50usize);
    let out = python::run_script(
        "page_check.py",
        args![
            url,
            photo,
            shots,
            x.to_string(),
            y.to_string(),
            "--key",
            key,
            "--chromium",
            chromium
        ],
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("page_check.py printed no JSON ({e}): {}", String::from_utf8_lossy(&out.stdout))
    });
    eprintln!("page_check: {report}\nscreenshots in {}", shots.display());

    // A file that is not an image got the server's message, with its code.
    assert_eq!(report["error"]["code"], "invalid_image", "{}", report["error"]);
    assert!(
        report["error"]["text"].as_str().unwrap().contains("not an image"),
        "{}",
        report["error"]
    );

    // The value under the cursor is the .npy's value at that pixel, exactly.
    let (px, py) = (report["x"].as_u64().unwrap() as usize, report["y"].as_u64().unwrap() as usize);
    assert!(
        px.abs_diff(x) <= 1 && py.abs_diff(y) <= 1,
        "hovered ({px}, {py}), aimed at ({x}, {y})"
    );
    let shown: f64 = report["value"].as_str().unwrap().parse().unwrap();
    let expected = npy.data[py * 640 + px];
    assert_eq!(shown, f64::from(expected), "the page's value at ({px}, {py})");
    assert!(report["readout"].as_str().unwrap().contains(&format!("x {px}, y {py}")));
    assert_eq!((report["width"].as_u64(), report["height"].as_u64()), (Some(640), Some(480)));
    assert!(report["model_line"].as_str().unwrap().contains("micro-fast"));

    // The page colours depth as the library does: its canvas is ?output=color, pixel for pixel.
    let canvas = rgb(&std::fs::read(shots.join("depth_canvas.png")).unwrap());
    assert_eq!(canvas.dimensions(), (640, 480));
    let differ = canvas.pixels().zip(color.pixels()).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{differ} pixels of the page's depth canvas differ from ?output=color");

    // The downloads are the server's bytes, under predict's file names.
    assert!(std::fs::read(shots.join("download.npy")).unwrap() == npy_bytes, "the .npy download");
    assert!(std::fs::read(shots.join("download_16bit.png")).unwrap() == png16, "the 16-bit PNG");
    assert_eq!(report["download_names"], serde_json::json!(["photo.npy", "photo_16bit.png"]));

    // The depth panel as shown on screen, and the 3-D view, are not blank.
    let panel = image::open(shots.join("depth.png")).unwrap().to_rgb8();
    assert!(colours(&panel) > 200, "the depth panel has {} colours", colours(&panel));
    assert_not_blank(&shots.join("viewer.png"), [0x0f, 0x17, 0x2a]);
    assert!(report["vertices"].as_u64().unwrap() > 10_000, "{}", report["vertices"]);
    assert!(shots.join("page.png").is_file() && shots.join("page_3d.png").is_file());
}

/// At least a fifth of the image is something other than the background colour, in many colours.
fn assert_not_blank(path: &Path, background: [u8; 3]) {
    let img = image::open(path).unwrap().to_rgb8();
    let drawn = img.pixels().filter(|p| p.0 != background).count();
    let total = (img.width() * img.height()) as usize;
    assert!(drawn * 5 > total, "{}: {drawn} of {total} pixels drawn", path.display());
    assert!(colours(&img) > 200, "{}: {} colours", path.display(), colours(&img));
}
