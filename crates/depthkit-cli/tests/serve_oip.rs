//! The Open Inference Protocol routes of `depthkit serve`, called by Triton's own Python client
//! (`tritonclient[http]` from PyPI, pinned in tests/python/requirements.txt) and checked
//! against `depthkit predict`'s `.npy` of the same image, and their errors.

#[macro_use]
mod common;

use common::http::{self, get};
use common::server::{fast_model, fixture_image, Server};
use common::{depthkit, python, stderr};

#[test]
fn tritonclient_gets_predicts_depth_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let model = common::tiny_model().with_file_name("micro-relative");
    let image = dir.path().join("photo.jpg");
    std::fs::write(&image, fixture_image("rgb_800x600.jpg")).unwrap();
    let out = dir.path().join("out");
    let o = depthkit(args!["predict", "-q", "--model", model, "--out", out, image]);
    assert!(o.status.success(), "{}", stderr(&o));
    let key = "triton-test-key-0123456789";
    let key_file = dir.path().join("key");
    std::fs::write(&key_file, key).unwrap();
    let s = Server::start(args!["--model", model, "--api-key-file", key_file]);
    let o = python::run_script(
        "triton_infer.py",
        args![s.addr, "micro-relative", image, out.join("photo.npy"), key],
    );
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(
        printed.contains("ok: binary infer") && printed.contains("ok: JSON infer"),
        "{printed}"
    );
    assert!(printed.contains("ok: two images in one request"), "{printed}");
}

#[test]
fn protocol_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let model = fast_model(dir.path());
    let s = Server::start(args!["--model", model]);
    let infer = "/v2/models/micro-fast/infer";
    let post_json = |path: &str, body: serde_json::Value| {
        http::request(
            &s.addr,
            "POST",
            path,
            &[("Content-Type", "application/json")],
            body.to_string().as_bytes(),
        )
        .unwrap()
    };
    let b64 = |bytes: &[u8]| {
        use base64::Engine as _;
        base64::engine::general_purpose::STANDARD.encode(bytes)
    };
    let png = fixture_image("rgb_640x480.png");
    let other = fixture_image("gray_300x200.png");
    let jpeg = fixture_image("rgb_800x600.jpg");
    let input = |name: &str, dtype: &str, data: serde_json::Value| serde_json::json!({ "inputs": [{ "name": name, "shape": [data.as_array().map_or(1, Vec::len)], "datatype": dtype, "data": data }] });
    let cases = [
        (input("image", "BYTES", serde_json::json!([b64(&png)])), 200, ""),
        (input("pixels", "BYTES", serde_json::json!([b64(&png)])), 400, "unknown input \"pixels\""),
        (input("image", "FP32", serde_json::json!([1.0])), 400, "datatype FP32"),
        (input("image", "BYTES", serde_json::json!(["%%%"])), 400, "not base64"),
        (
            input("image", "BYTES", serde_json::json!([b64(&jpeg[..jpeg.len() / 3])])),
            400,
            "truncated JPEG",
        ),
        (input("image", "BYTES", serde_json::json!([b64(&png), b64(&other)])), 400, "same size"),
        (serde_json::json!({ "inputs": [] }), 400, "one, a BYTES tensor"),
        (serde_json::json!({ "nonsense": 1 }), 400, "not valid JSON for the protocol"),
    ];
    for (body, status, text) in cases {
        let r = post_json(infer, body.clone());
        assert_eq!(r.status, status, "{body}: {}", r.text());
        if status != 200 {
            let message = r.json()["error"].as_str().unwrap().to_string();
            assert!(message.contains(text), "{message}");
        } else {
            let j = r.json();
            assert_eq!(j["outputs"][0]["shape"], serde_json::json!([1, 480, 640]));
            assert_eq!(j["outputs"][0]["data"].as_array().unwrap().len(), 480 * 640);
        }
    }
    let tiny = common::server::png(&image::RgbImage::new(8, 8));
    let many: Vec<String> = (0..65).map(|_| b64(&tiny)).collect();
    let r = post_json(infer, input("image", "BYTES", serde_json::json!(many)));
    assert_eq!(r.status, 400);
    assert!(r.json()["error"].as_str().unwrap().contains("65 images in one request"));
    let unknown = post_json(
        "/v2/models/other/infer",
        input("image", "BYTES", serde_json::json!([b64(&png)])),
    );
    assert_eq!(unknown.status, 404);
    assert!(unknown.json()["error"]
        .as_str()
        .unwrap()
        .contains("this server serves \"micro-fast\""));
    assert_eq!(get(&s.addr, "/v2/models/micro-fast/versions/2").status, 404);
    assert_eq!(get(&s.addr, "/v2/models/micro-fast/versions/1/ready").status, 200);
    // A binary header length past the body.
    let r = http::request(
        &s.addr,
        "POST",
        infer,
        &[("Inference-Header-Content-Length", "999")],
        br#"{"inputs": []}"#,
    )
    .unwrap();
    assert_eq!(r.status, 400);
    assert!(r.json()["error"].as_str().unwrap().contains("Inference-Header-Content-Length 999"));
    assert_eq!(get(&s.addr, "/v2").json()["extensions"][0], "binary_tensor_data");
}
