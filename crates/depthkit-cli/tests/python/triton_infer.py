"""Calls `depthkit serve` with Triton's own HTTP client (tritonclient, from PyPI) and checks
the Open Inference Protocol answers against `depthkit predict`'s .npy of the same images.

Usage: triton_infer.py HOST:PORT MODEL_NAME IMAGE EXPECTED.npy [API_KEY]
Prints one "ok: ..." line per check; any failure raises (exit status 1).
"""

import base64
import sys

import numpy as np
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException


def main() -> None:
    url, name, image_path, expected_path = sys.argv[1:5]
    key = sys.argv[5] if len(sys.argv) > 5 else None

    def auth():
        # A fresh dict per call: infer() adds Inference-Header-Content-Length to the dict it
        # is given, which would then mislabel the next, plain JSON request.
        return {"Authorization": f"Bearer {key}"} if key else None

    image = open(image_path, "rb").read()
    expected = np.load(expected_path)
    assert expected.dtype == np.float32 and expected.ndim == 2, expected.dtype

    client = httpclient.InferenceServerClient(url=url)
    assert client.is_server_live(headers=auth()), "server not live"
    assert client.is_server_ready(headers=auth()), "server not ready"
    assert client.is_model_ready(name, headers=auth()), "model not ready"
    meta = client.get_model_metadata(name, headers=auth())
    assert meta["inputs"][0]["name"] == "image" and meta["inputs"][0]["datatype"] == "BYTES", meta
    assert meta["outputs"][0]["name"] == "predicted_depth", meta
    assert meta["outputs"][0]["datatype"] == "FP32", meta
    print("ok: live, ready, metadata")

    # Binary tensor data both ways (the extension), the client's default.
    inp = httpclient.InferInput("image", [1], "BYTES")
    inp.set_data_from_numpy(np.array([image], dtype=np.object_), binary_data=True)
    out = httpclient.InferRequestedOutput("predicted_depth", binary_data=True)
    result = client.infer(name, [inp], outputs=[out], request_id="binary-1", headers=auth())
    depth = result.as_numpy("predicted_depth")
    assert depth.dtype == np.float32 and depth.shape == (1,) + expected.shape, depth.shape
    assert np.array_equal(depth[0], expected), np.abs(depth[0] - expected).max()
    assert result.get_response()["id"] == "binary-1"
    print(f"ok: binary infer, {depth.shape}, bit-identical to depthkit predict")

    # Plain JSON both ways: the image base64 in a BYTES element, the depth as numbers.
    inp = httpclient.InferInput("image", [1], "BYTES")
    b64 = base64.b64encode(image).decode("ascii")
    inp.set_data_from_numpy(np.array([b64], dtype=np.object_), binary_data=False)
    out = httpclient.InferRequestedOutput("predicted_depth", binary_data=False)
    result = client.infer(name, [inp], outputs=[out], headers=auth())
    depth = result.as_numpy("predicted_depth")
    assert depth.shape == (1,) + expected.shape, depth.shape
    assert np.array_equal(depth[0].astype(np.float32), expected)
    print("ok: JSON infer, bit-identical")

    # Two images in one request, no outputs named (all of them, binary).
    inp = httpclient.InferInput("image", [2], "BYTES")
    inp.set_data_from_numpy(np.array([image, image], dtype=np.object_), binary_data=True)
    result = client.infer(name, [inp], headers=auth())
    depth = result.as_numpy("predicted_depth")
    assert depth.shape == (2,) + expected.shape, depth.shape
    assert np.array_equal(depth[0], expected) and np.array_equal(depth[1], expected)
    print("ok: two images in one request")

    # The client's own error path: an unknown model.
    try:
        client.infer("no-such-model", [inp], headers=auth())
    except InferenceServerException as e:
        assert "unknown model" in str(e), str(e)
        print("ok: unknown model refused:", e.message())
    else:
        raise AssertionError("an unknown model was accepted")


if __name__ == "__main__":
    main()
