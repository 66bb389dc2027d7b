//! `depthkit serve`, the real binary on 127.0.0.1: `/v1/depth` against `depthkit predict`'s
//! files, bad input, limits, the key, metrics, backpressure, cancellation and shutdown.

#[macro_use]
mod common;

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use common::http::{self, get, post};
use common::python::read_ply;
use common::server::{self, fast_metric_model, fast_model, fixture_image, Server};
use common::{depthkit, stderr};

/// The value of an unlabelled sample in `/metrics`.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

/// Waits until `/metrics` shows `name` at `value` (or fails after 20 s).
fn wait_metric(s: &Server, name: &str, value: f64) {
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        let text = get(&s.addr, "/metrics").text();
        if metric(&text, name) == value {
            return;
        }
        assert!(std::time::Instant::now() < deadline, "{name} never reached {value}:\n{text}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn predict_files(model: &Path, image: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec!["predict", "-q", "--model"];
    let model = model.to_str().unwrap();
    args.push(model);
    args.extend_from_slice(extra);
    args.extend(["--out", out.to_str().unwrap(), image.to_str().unwrap()]);
    let os: Vec<&std::ffi::OsStr> = args.iter().map(std::ffi::OsStr::new).collect();
    let o = depthkit(&os);
    assert!(o.status.success(), "predict failed: {}", stderr(&o));
}

#[test]
fn depth_outputs_are_predicts_files_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let image = dir.path().join("photo.png");
    std::fs::write(&image, fixture_image("rgb_640x480.png")).unwrap();
    let out = dir.path().join("out");
    predict_files(&model, &image, &out, &["--color", "turbo", "--png16", "--side-by-side"]);
    let s = Server::start(args!["--model", model]);
    let bytes = std::fs::read(&image).unwrap();
    for (query, file, content_type) in [
        ("", "photo.npy", "application/x-npy"),
        ("?output=npy", "photo.npy", "application/x-npy"),
        ("?output=png", "photo.png", "image/png"),
        ("?output=png16", "photo_16bit.png", "image/png"),
        ("?output=color&colormap=turbo", "photo_color.png", "image/png"),
        ("?output=side-by-side&colormap=turbo", "photo_side.png", "image/png"),
    ] {
        let r = post(&s.addr, &format!("/v1/depth{query}"), "image/png", &bytes);
        assert_eq!(r.status, 200, "{query}: {}", r.text());
        assert_eq!(r.header("content-type"), Some(content_type), "{query}");
        assert!(r.body == std::fs::read(out.join(file)).unwrap(), "{query}: differs from {file}");
        assert_eq!(r.header("x-depthkit-size"), Some("640x480"));
        assert_eq!(r.header("x-depthkit-kind"), Some("relative"));
        assert_eq!(r.header("x-depthkit-model"), Some("micro-fast"));
        assert!(r.header("server-timing").is_some_and(|t| t.contains("infer;dur=")));
    }
    // The JSON variant carries the same numbers, and the headers' range is the map's.
    let npy = depthkit::npy::read_npy(&out.join("photo.npy")).unwrap();
    let r = post(&s.addr, "/v1/depth?output=json", "image/png", &bytes);
    let j = r.json();
    assert_eq!((j["width"].as_u64(), j["height"].as_u64()), (Some(640), Some(480)));
    assert_eq!((j["model"].as_str(), j["kind"].as_str()), (Some("micro-fast"), Some("relative")));
    assert!(j["timing_ms"]["infer"].as_f64().is_some_and(|t| t > 0.0), "{}", j["timing_ms"]);
    let rows = j["depth"].as_array().unwrap();
    assert_eq!(rows.len(), 480);
    let values: Vec<f32> = rows
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32))
        .collect();
    assert!(values == npy.data, "JSON depth differs from predict's .npy");
    let lo = npy.data.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = npy.data.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    assert_eq!(j["min"].as_f64().map(|v| v as f32), Some(lo));
    let r = post(&s.addr, "/v1/depth", "image/png", &bytes);
    assert_eq!(r.header("x-depthkit-min").and_then(|v| v.parse::<f32>().ok()), Some(lo));
    assert_eq!(r.header("x-depthkit-max").and_then(|v| v.parse::<f32>().ok()), Some(hi));

    // Multipart, and a JPEG with an EXIF rotation: the same as predict on the file.
    let jpeg = dir.path().join("rot.jpg");
    std::fs::write(&jpeg, fixture_image("exif_rot6_240x320.jpg")).unwrap();
    predict_files(&model, &jpeg, &out, &[]);
    let (body, content_type) =
        http::multipart("image", "../../etc/passwd", &std::fs::read(&jpeg).unwrap());
    let r = post(&s.addr, "/v1/depth", &content_type, &body);
    assert_eq!(r.status, 200, "{}", r.text());
    assert!(r.body == std::fs::read(out.join("rot.npy")).unwrap(), "multipart JPEG differs");
    let (body, content_type) = http::multipart("file", "x.jpg", &std::fs::read(&jpeg).unwrap());
    assert_eq!(post(&s.addr, "/v1/depth", &content_type, &body).status, 200, "any file field");
}

#[test]
fn ply_output_is_predicts_point_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_metric_model(dir.path());
    let image = dir.path().join("photo.png");
    std::fs::write(&image, fixture_image("rgb_640x480.png")).unwrap();
    let bytes = std::fs::read(&image).unwrap();
    let s = Server::start(args!["--model", model]);
    for (query, flags) in [
        (
            "fov-x=60&stride=4&max-depth=15",
            &["--fov-x", "60", "--ply-stride", "4", "--max-depth", "15"][..],
        ),
        (
            "fx=500&fy=510&cy=200.5&stride=3",
            &["--fx", "500", "--fy", "510", "--cy", "200.5", "--ply-stride", "3"][..],
        ),
        ("fov-y=45", &["--fov-y", "45"][..]),
    ] {
        let out = dir.path().join(format!("out-{}", query.len()));
        let mut extra = vec!["--ply"];
        extra.extend_from_slice(flags);
        predict_files(&model, &image, &out, &extra);
        let r = post(&s.addr, &format!("/v1/depth?output=ply&{query}"), "image/png", &bytes);
        assert_eq!(r.status, 200, "{query}: {}", r.text());
        assert_eq!(r.header("content-type"), Some("application/octet-stream"));
        assert!(r.header("content-disposition").is_some_and(|d| d.contains("depth.ply")));
        let served = dir.path().join("served.ply");
        std::fs::write(&served, &r.body).unwrap();
        // Read back by plyfile (not depthkit's code): the same points and colours as predict's.
        let ours = read_ply(&served, dir.path());
        let theirs = read_ply(&out.join("photo.ply"), dir.path());
        assert_eq!(ours.header["count"], theirs.header["count"], "{query}");
        assert!(ours.vertices == theirs.vertices, "{query}: the points differ from predict --ply");
        assert!(ours.vertices.len() > 1000, "{query}: {} points", ours.vertices.len());
        let n = ours.vertices.len().to_string();
        assert_eq!(r.header("x-depthkit-points"), Some(n.as_str()), "{query}");
        let comments = ours.header["comments"].to_string();
        assert!(comments.contains("Software: depthkit") && comments.contains("units: metres"));
        assert!(comments.contains("intrinsics: fx "), "{comments}");
    }
    // Bad camera options are refused before the body is read, with a message naming them.
    for (query, needle) in [
        ("output=ply", "needs a camera"),
        ("output=ply&fov-x=0", "fov-x=0"),
        ("output=ply&fov-x=180", "fov-x=180"),
        ("output=ply&fov-x=abc", "fov-x"),
        ("output=ply&fx=-3", "fx=-3"),
        ("output=ply&fx=500&fy=0", "fy=0"),
        ("output=ply&fx=500&cx=inf", "cx=inf"),
        ("output=ply&cx=10", "need fx"),
        ("output=ply&fov-y=50&cy=3", "need fx"),
        ("output=ply&fx=500&fov-x=60", "not both"),
        ("output=ply&fov-x=60&stride=0", "stride=0"),
        ("output=ply&fov-x=60&stride=-1", "stride"),
        ("output=ply&fov-x=60&max-depth=-2", "max-depth=-2"),
        ("output=npy&fov-x=60", "output=ply only"),
        ("fx=500&stride=2", "fx, stride apply to output=ply only"),
    ] {
        let r = post(&s.addr, &format!("/v1/depth?{query}"), "image/png", &bytes);
        assert_eq!(r.status, 400, "{query}: {}", r.text());
        let e = &r.json()["error"];
        assert_eq!(e["code"], "bad_query", "{query}");
        assert!(e["message"].as_str().unwrap().contains(needle), "{query}: {e}");
    }
    // A relative model's disparity has no metres: 422, naming the way out.
    let relative = Server::start(args!["--model", fast_model(dir.path())]);
    let r = post(&relative.addr, "/v1/depth?output=ply&fov-x=60", "image/png", &bytes);
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["error"]["code"], "needs_metric");
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("--align-to"));
}

#[test]
fn bad_requests_get_json_errors_and_the_server_stays_up() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let s = Server::start(args![
        "--model",
        model,
        "--max-body-mb",
        "1",
        "--max-image-pixels",
        "1000000"
    ]);
    let good = fixture_image("rgb_640x480.png");
    let jpeg = fixture_image("rgb_800x600.jpg");
    let sliver = server::png(&image::RgbImage::new(10_000, 1));
    let (no_file, multipart_type) = http::multipart("image", "x", b"");
    let cases = vec![
        (
            "truncated JPEG",
            "image/jpeg",
            jpeg[..jpeg.len() / 2].to_vec(),
            400,
            "invalid_image",
            "truncated",
        ),
        ("zero bytes", "image/png", Vec::new(), 400, "empty_body", "0 bytes"),
        (
            "not an image",
            "application/octet-stream",
            b"hello world".to_vec(),
            400,
            "invalid_image",
            "not an image",
        ),
        (
            "bomb",
            "image/png",
            server::bomb_png(50_000, 50_000),
            400,
            "invalid_image",
            "decompression bomb",
        ),
        (
            "too many pixels",
            "image/png",
            server::png(&image::RgbImage::new(1001, 1000)),
            400,
            "invalid_image",
            "more than the limit of 1000000",
        ),
        ("sliver", "image/png", sliver, 422, "unsupported_image", "too elongated"),
        ("wrong type", "text/plain", good.clone(), 415, "unsupported_media_type", "text/plain"),
        (
            "form type",
            "application/x-www-form-urlencoded",
            good.clone(),
            415,
            "unsupported_media_type",
            "multipart",
        ),
        ("empty multipart field", multipart_type.as_str(), no_file, 400, "empty_body", "0 bytes"),
    ];
    for (what, content_type, body, status, code, text) in &cases {
        let r = post(&s.addr, "/v1/depth", content_type, body);
        assert_eq!(r.status, *status, "{what}: {}", r.text());
        let j = r.json();
        assert_eq!(j["error"]["code"], *code, "{what}: {j}");
        let message = j["error"]["message"].as_str().unwrap();
        assert!(message.contains(text), "{what}: {message}");
    }
    // A declared length over the limit is refused before the body is sent...
    let r = http::post_expecting(&s.addr, "/v1/depth", (1 << 20) + 1).unwrap();
    assert_eq!((r.status, r.json()["error"]["code"].as_str()), (413, Some("body_too_large")));
    // ...and a body without a length is cut off at the limit.
    let mut stream = http::connect(&s.addr);
    let head = http::head(
        "POST",
        "/v1/depth",
        &[("Content-Type", "image/png"), ("Transfer-Encoding", "chunked")],
    );
    stream.write_all(&head).unwrap();
    let chunk = vec![7u8; 64 << 10];
    for _ in 0..17 {
        stream.write_all(format!("{:x}\r\n", chunk.len()).as_bytes()).unwrap();
        stream.write_all(&chunk).unwrap();
        stream.write_all(b"\r\n").unwrap();
    }
    stream.write_all(b"0\r\n\r\n").unwrap();
    let r = http::read_response(&mut stream).unwrap();
    assert_eq!(r.status, 413, "{}", r.text());
    // Routes, methods, queries.
    for (method, path, status, code) in [
        ("GET", "/nope", 404, "not_found"),
        ("DELETE", "/v1/depth", 405, "method_not_allowed"),
        ("POST", "/v1/depth?output=ply", 400, "bad_query"),
        ("POST", "/v1/depth?colormap=rainbow", 400, "bad_query"),
        ("POST", "/v1/depth?outptu=png", 400, "bad_query"),
    ] {
        let r =
            http::request(&s.addr, method, path, &[("Content-Type", "image/png")], &good).unwrap();
        assert_eq!(
            (r.status, r.json()["error"]["code"].as_str()),
            (status, Some(code)),
            "{method} {path}"
        );
    }
    assert_eq!(post(&s.addr, "/v1/depth", "image/png", &good).status, 200);
    assert_eq!(get(&s.addr, "/healthz").status, 200);
    let metrics = get(&s.addr, "/metrics").text();
    assert!(metrics.contains(
        "depthkit_http_requests_total{route=\"/v1/depth\",method=\"POST\",status=\"400\"}"
    ));
}

#[test]
fn the_key_guards_every_route_but_health() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let key = "test-key-0123456789abcdef";
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, format!("{key}\n")).unwrap();
    let s = Server::start(args!["--model", model, "--api-key-file", key_file]);
    // The health checks, and the page with its static files (it asks for the key itself).
    for open in
        ["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/", "/assets/app.js"]
    {
        assert_eq!(get(&s.addr, open).status, 200, "{open}");
    }
    let bearer = format!("Bearer {key}");
    for path in ["/v1/models", "/metrics", "/v2/models/micro-fast"] {
        let r = get(&s.addr, path);
        assert_eq!(r.status, 401, "{path}");
        assert_eq!(r.header("www-authenticate"), Some("Bearer"));
        let wrong =
            http::request(&s.addr, "GET", path, &[("Authorization", "Bearer nope")], &[]).unwrap();
        assert_eq!(wrong.status, 401, "{path}");
        let right =
            http::request(&s.addr, "GET", path, &[("Authorization", &bearer)], &[]).unwrap();
        assert_eq!(right.status, 200, "{path}: {}", right.text());
    }
    // The protocol's routes answer in the protocol's error shape.
    assert!(get(&s.addr, "/v2/models/micro-fast").json()["error"].is_string());
    let img = fixture_image("rgb_640x480.png");
    assert_eq!(post(&s.addr, "/v1/depth", "image/png", &img).status, 401);
    let r = http::request(
        &s.addr,
        "POST",
        "/v1/depth",
        &[("Content-Type", "image/png"), ("Authorization", &bearer)],
        &img,
    )
    .unwrap();
    assert_eq!(r.status, 200);

    // A short key is refused at startup, before anything listens.
    std::fs::write(&key_file, "short\n").unwrap();
    let o = depthkit(args!["serve", "--model", model, "--port", "0", "--api-key-file", key_file]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("at least 16"), "{}", stderr(&o));
}

#[test]
fn metrics_and_models_describe_the_service() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let s = Server::start(args!["--model", model, "--max-batch", "3", "--model-name", "depth"]);
    assert_eq!(
        post(&s.addr, "/v1/depth", "image/png", &fixture_image("gray_300x200.png")).status,
        200
    );
    let models = get(&s.addr, "/v1/models").json();
    let m = &models["models"][0];
    assert_eq!(
        (m["name"].as_str(), m["kind"].as_str(), m["ready"].as_bool()),
        (Some("depth"), Some("relative"), Some(true))
    );
    let r = get(&s.addr, "/metrics");
    assert!(r.header("content-type").is_some_and(|t| t.starts_with("text/plain; version=0.0.4")));
    let text = r.text();
    for needle in [
        "depthkit_http_requests_total{route=\"/v1/depth\",method=\"POST\",status=\"200\"} 1",
        "depthkit_http_request_duration_seconds_bucket{route=\"/v1/depth\",le=\"+Inf\"} 1",
        "depthkit_batch_size_bucket{le=\"3\"} 1",
        "# TYPE depthkit_queue_depth gauge",
        "depthkit_model_ready 1",
    ] {
        assert!(text.contains(needle), "no {needle:?} in\n{text}");
    }
    assert_eq!(metric(&text, "depthkit_queue_depth"), 0.0);
    assert_eq!(get(&s.addr, "/").status, 200);
}

/// The micro model at its real 518-pixel size rule: slow enough (tens of milliseconds per
/// image) that requests can be caught waiting.
fn slow_model() -> std::path::PathBuf {
    common::tiny_model().with_file_name("tiny-relative")
}

#[test]
fn a_full_queue_answers_429_and_a_client_that_leaves_costs_nothing() {
    let s = Server::start(args![
        "--model",
        slow_model(),
        "--queue",
        "2",
        "--max-batch",
        "1",
        "--max-delay-ms",
        "0"
    ]);
    let img = fixture_image("rgb_640x480.png");
    let addr = s.addr.clone();
    let body = img.clone();
    let first = std::thread::spawn(move || post(&addr, "/v1/depth", "image/png", &body));
    wait_metric(&s, "depthkit_in_flight_requests", 1.0);
    // The second request waits behind the first, then its client hangs up.
    let mut gone = http::connect(&s.addr);
    let len = img.len().to_string();
    let mut req =
        http::head("POST", "/v1/depth", &[("Content-Type", "image/png"), ("Content-Length", &len)]);
    req.extend_from_slice(&img);
    gone.write_all(&req).unwrap();
    wait_metric(&s, "depthkit_queue_depth", 1.0);
    // The queue holds 2: a third request is refused at once.
    let r = post(&s.addr, "/v1/depth", "image/png", &img);
    assert_eq!(r.status, 429, "{}", r.text());
    assert_eq!(r.header("retry-after"), Some("1"));
    assert_eq!(r.json()["error"]["code"], "queue_full");
    drop(gone);
    assert_eq!(first.join().unwrap().status, 200);
    wait_metric(&s, "depthkit_cancelled_total", 1.0);
    let text = get(&s.addr, "/metrics").text();
    assert_eq!(metric(&text, "depthkit_batch_size_count"), 1.0, "the abandoned image ran:\n{text}");
    assert_eq!(metric(&text, "depthkit_queue_full_total"), 1.0);
    assert_eq!(
        post(&s.addr, "/v1/depth", "image/png", &fixture_image("gray_300x200.png")).status,
        200
    );
}

#[test]
fn sigterm_finishes_the_admitted_requests_then_exits_0() {
    let mut s = Server::start(args!["--model", slow_model(), "--max-batch", "1"]);
    let img = fixture_image("rgb_640x480.png");
    let clients: Vec<_> = (0..3)
        .map(|_| {
            let (addr, body) = (s.addr.clone(), img.clone());
            std::thread::spawn(move || post(&addr, "/v1/depth", "image/png", &body))
        })
        .collect();
    wait_metric(&s, "depthkit_in_flight_requests", 3.0);
    s.signal("TERM");
    for c in clients {
        let r = c.join().unwrap();
        assert_eq!(r.status, 200, "{}", r.text());
    }
    let status =
        s.wait_exit(Duration::from_secs(20)).expect("the server did not exit after SIGTERM");
    assert_eq!(status.code(), Some(0), "{}", s.log());
    assert!(s.log().contains("SIGTERM: stopped after answering"), "{}", s.log());
    assert!(std::net::TcpStream::connect(&s.addr).is_err(), "still accepting after exit");
}

#[test]
fn a_request_that_stalls_times_out() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let s = Server::start(args!["--model", model, "--request-timeout-s", "1"]);
    let mut stream = http::connect(&s.addr);
    // Promises 1000 bytes, sends 10.
    let head = http::head(
        "POST",
        "/v1/depth",
        &[("Content-Type", "image/png"), ("Content-Length", "1000")],
    );
    stream.write_all(&head).unwrap();
    stream.write_all(&[0u8; 10]).unwrap();
    let start = std::time::Instant::now();
    let r = http::read_response(&mut stream).unwrap();
    assert_eq!((r.status, r.json()["error"]["code"].as_str()), (503, Some("timeout")));
    assert!(start.elapsed() < Duration::from_secs(10));
    assert_eq!(metric(&get(&s.addr, "/metrics").text(), "depthkit_in_flight_requests"), 0.0);
}

#[test]
fn a_client_that_stalls_in_its_request_head_is_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let s = Server::start(args!["--model", model, "--header-timeout-s", "1"]);
    let mut stalled = Vec::new();
    for partial in ["GET /v1/mod", "POST /v1/depth HTTP/1.1\r\nHost: localhost\r\nContent-Ty"] {
        let mut stream = http::connect(&s.addr);
        stream.write_all(partial.as_bytes()).unwrap();
        stalled.push(stream);
    }
    // An idle connection that never sends anything is closed the same way.
    stalled.push(http::connect(&s.addr));
    let start = std::time::Instant::now();
    for mut stream in stalled {
        stream.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        // The server closes the connection (perhaps after a 408): read to the end.
        let mut rest = Vec::new();
        let closed = match std::io::Read::read_to_end(&mut stream, &mut rest) {
            Ok(_) => true,
            Err(e) => e.kind() == std::io::ErrorKind::ConnectionReset,
        };
        assert!(closed, "the stalled connection was not closed");
        let text = String::from_utf8_lossy(&rest);
        assert!(rest.is_empty() || text.starts_with("HTTP/1.1 408"), "{text}");
    }
    let took = start.elapsed();
    assert!(took >= Duration::from_millis(700) && took < Duration::from_secs(8), "{took:?}");
    // The server goes on serving.
    assert_eq!(get(&s.addr, "/healthz").status, 200);
}

#[test]
fn another_address_without_a_key_warns() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    // 0.0.0.0 with port 0: the warning is printed before the listening line; nothing connects.
    let s = Server::spawn_on("0.0.0.0", args!["--model", model]);
    let log = s.log();
    assert!(
        log.contains("warning: listening on 0.0.0.0:")
            && log.contains("reachable from other machines, with no --api-key-file"),
        "{log}"
    );
    assert!(log.find("warning:") < log.find("listening on http://"), "{log}");
    drop(s);
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, "warn-key-0123456789abcdef\n").unwrap();
    let s = Server::spawn_on("0.0.0.0", args!["--model", model, "--api-key-file", key_file]);
    assert!(!s.log().contains("warning:"), "{}", s.log());
    let s = Server::spawn(args!["--model", model]);
    assert!(!s.log().contains("warning:"), "{}", s.log());
}

#[test]
fn startup_failures_exit_2_with_a_message() {
    // A model that cannot load: the server had started listening, then stops.
    let mut s = Server::spawn(args!["--model", "/no/such/model-dir"]);
    let status = s.wait_exit(Duration::from_secs(20)).expect("did not exit");
    assert_eq!(status.code(), Some(2), "{}", s.log());
    assert!(s.log().contains("loading model /no/such/model-dir"), "{}", s.log());
    // A port in use.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let o =
        depthkit(args!["serve", "--model", slow_model(), "--host", "127.0.0.1", "--port", port]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("cannot listen on 127.0.0.1:"), "{}", stderr(&o));
}
