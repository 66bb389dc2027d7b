"""The depthkit Python package against the committed reference fixtures.

Run by crates/depthkit-cli/tests/python_package.rs (part of `cargo test --workspace`), which
puts the extension module that cargo built on PYTHONPATH and sets:
  DEPTHKIT_FIXTURES  crates/depthkit/tests/fixtures/depth_anything (exported from transformers
                     by scripts/reference/export_depth_anything.py; versions in its manifest)
  DEPTHKIT_TEST_RUN  a minuscule `depthkit train` run folder
  DEPTHKIT_TEST_CLI  a folder of `depthkit predict` outputs of that run on DEPTHKIT_TEST_IMAGE
  DEPTHKIT_TEST_IMAGE
The bounds are the Rust tests' (crates/depthkit/tests/depth_anything.rs): pixel_values
bit-identical, predicted_depth within 1e-5 relative, the 8-bit depth image within ±1.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import depthkit

FIXTURES = Path(os.environ["DEPTHKIT_FIXTURES"])
MANIFEST = json.loads((FIXTURES / "manifest.json").read_text())
MODELS = ["tiny-relative", "tiny-metric"]


def model_dir(name: str) -> str:
    return str(FIXTURES / "models" / name)


@pytest.fixture(scope="module", params=MODELS)
def model(request):
    return request.param, depthkit.DepthAnything.from_pretrained(model_dir(request.param))


def image_cases():
    out = []
    for path in sorted((FIXTURES / "images").iterdir()):
        out.append((path.stem, path))
    return out


def sampled_rel_err(entry: dict, folder: Path, got: np.ndarray) -> float:
    """max |ours - theirs| / max |theirs| on the sampled positions and the statistics, as the
    Rust tests' `Sampled::rel_err`."""
    sample = entry["sample"]
    want = np.load(folder / sample["file"])
    h, w = entry["shape"][-2:]
    assert got.shape == tuple(entry["shape"]), (got.shape, entry["shape"])
    ys, xs = np.mgrid[0:h, 0:w]
    on = (ys % sample["stride"] == 0) & (xs % sample["stride"] == 0)
    on |= np.isin(ys, sample["rows"]) | np.isin(xs, sample["cols"])
    taken = got.reshape(-1, h, w)[:, on].reshape(-1)
    assert taken.size == want.size
    err = np.max(np.abs(taken.astype(np.float64) - want.astype(np.float64)))
    v = got.astype(np.float64).ravel()
    ours = {
        "min": v.min(),
        "max": v.max(),
        "mean": v.mean(),
        "std": v.std(),
        "p01": np.percentile(v, 1),
        "p50": np.percentile(v, 50),
        "p99": np.percentile(v, 99),
    }
    stat_err = max(abs(ours[k] - entry[k]) for k in ours)
    return max(err, stat_err) / entry["abs_max"]


def as_inputs(path: Path):
    """The same image as a path, a PIL image, a C-contiguous array and a strided view."""
    pil = Image.open(path)
    rgb = np.asarray(depthkit._as_input(pil, 0))
    padded = np.zeros((rgb.shape[0] + 2, rgb.shape[1] + 4, 3), np.uint8)
    padded[1:-1, 2:-2] = rgb
    view = padded[1:-1, 2:-2]
    assert not view.flags["C_CONTIGUOUS"]
    return {"path": path, "str": str(path), "pil": pil, "array": np.ascontiguousarray(rgb),
            "strided": view, "bytes": path.read_bytes()}


def test_pixel_values_are_the_processors_bit_for_bit_for_every_input_kind():
    model = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"))
    checked = 0
    for stem, path in image_cases():
        case = MANIFEST["cases"]["preprocess"].get(stem, {})
        if "pixel_values_shape" not in case:
            continue
        for kind, image in as_inputs(path).items():
            x = model.preprocess(image)
            assert x.dtype == np.float32 and list(x.shape) == case["pixel_values_shape"], kind
            digest = hashlib.sha256(x.astype("<f4").tobytes()).hexdigest()
            assert digest == case["pixel_values_sha256"], f"{stem} as {kind}"
        checked += 1
    assert checked >= 6


def test_predicted_depth_matches_transformers_and_every_input_kind_agrees(model):
    name, m = model
    cases = MANIFEST["cases"][name]
    checked = 0
    for stem, path in image_cases():
        if stem not in cases:
            continue
        expected = FIXTURES / "expected" / name / stem
        out = m.predict(path)
        assert out.predicted_depth.dtype == np.float32
        assert out.kind == ("metric" if "metric" in name else "relative")
        err = sampled_rel_err(cases[stem]["predicted_depth"], expected, out.predicted_depth)
        assert err <= 1e-5, f"{name}/{stem}: relative error {err:e}"
        gray = np.asarray(out.depth, dtype=np.int16)
        want = np.asarray(Image.open(expected / "depth.png").convert("L"), dtype=np.int16)
        diff = np.abs(gray - want)
        assert diff.max() <= 1 and (diff > 0).mean() <= 1e-3, f"{name}/{stem}: depth image"
        for kind, image in as_inputs(path).items():
            same = m.predict(image).predicted_depth
            np.testing.assert_array_equal(same, out.predicted_depth, err_msg=f"{stem} as {kind}")
        checked += 1
    assert checked >= (6 if name == "tiny-relative" else 1), checked


def test_batch_equals_singles_and_the_pipeline_has_the_transformers_shape():
    m = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"))
    paths = [p for _, p in image_cases()][:5]
    paths += paths[:2]  # equal sizes share a forward pass
    batch = m.predict_batch(paths, batch_size=3)
    for p, b in zip(paths, batch):
        np.testing.assert_array_equal(b.predicted_depth, m.predict(p).predicted_depth, str(p))
    pipe = depthkit.pipeline("depth-estimation", model=model_dir("tiny-relative"))
    one = pipe(str(paths[0]))
    assert set(one) == {"predicted_depth", "depth"}
    assert isinstance(one["depth"], Image.Image) and one["depth"].mode == "L"
    np.testing.assert_array_equal(one["predicted_depth"], batch[0].predicted_depth)
    many = pipe(paths[:2])
    assert isinstance(many, list) and len(many) == 2
    with pytest.raises(ValueError, match="depth-estimation"):
        depthkit.pipeline("image-classification", model=model_dir("tiny-relative"))


def test_outputs_are_owned_numpy_arrays_not_copies_of_copies():
    m = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), threads=1)
    d = m.predict(image_cases()[0][1]).predicted_depth
    assert d.flags["C_CONTIGUOUS"] and d.flags["WRITEABLE"]
    # The buffer came from Rust (a Vec handed to numpy), not from a numpy allocation.
    assert d.base is not None


def test_a_training_run_is_a_model_with_the_clis_numbers_and_files(tmp_path):
    run = os.environ["DEPTHKIT_TEST_RUN"]
    image = Path(os.environ["DEPTHKIT_TEST_IMAGE"])
    cli = Path(os.environ["DEPTHKIT_TEST_CLI"]) / image.stem
    m = depthkit.DepthAnything.from_pretrained(run)
    assert m.kind == "metric" and m.max_depth is None
    out = m.predict(image)
    np.testing.assert_array_equal(out.predicted_depth, np.load(str(cli) + ".npy"))
    written = out.save(tmp_path / image.stem)
    for path, suffix in zip(written, [".npy", ".png"]):
        assert Path(path).read_bytes() == Path(str(cli) + suffix).read_bytes(), suffix
    with pytest.raises(FileExistsError, match="overwrite"):
        out.save(tmp_path / image.stem)
    out.save(tmp_path / image.stem, overwrite=True)
    foreign = tmp_path / "theirs"
    Path(str(foreign) + ".png").write_bytes(b"someone else's file")
    with pytest.raises(FileExistsError, match="not written by depthkit"):
        out.save(foreign, overwrite=True)
    assert Path(str(foreign) + ".png").read_bytes() == b"someone else's file"
    assert not Path(str(foreign) + ".npy").exists()
    with pytest.raises(ValueError, match="train run"):
        m.preprocess(image)


def test_metrics_are_the_standard_ones():
    rng = np.random.default_rng(7)
    gt = rng.uniform(1.0, 10.0, (24, 32)).astype(np.float32)
    pred = (gt * rng.uniform(0.8, 1.25, gt.shape)).astype(np.float32)
    r = depthkit.metrics(pred, gt, align="none")
    p, g = pred.astype(np.float64), gt.astype(np.float64)
    assert r["abs_rel"] == pytest.approx(np.mean(np.abs(p - g) / g), rel=1e-9)
    assert r["rmse"] == pytest.approx(np.sqrt(np.mean((p - g) ** 2)), rel=1e-9)
    ratio = np.maximum(p / g, g / p)
    assert r["d1"] == pytest.approx(np.mean(ratio < 1.25), rel=1e-12)
    # A disparity prediction with an unknown scale and shift is recovered exactly.
    disp = (3.0 / gt + 0.25).astype(np.float32)
    mask = np.ones(gt.shape, bool)
    mask[:4] = False
    fit = depthkit.metrics(disp, gt, mask)
    assert fit["abs_rel"] < 1e-5 and fit["d1"] == 1.0
    with pytest.raises(ValueError, match="shape"):
        depthkit.metrics(pred[:2], gt)
    with pytest.raises(ValueError, match="no valid pixel"):
        depthkit.metrics(pred, gt, np.zeros(gt.shape, bool))
    with pytest.raises(ValueError, match="align"):
        depthkit.metrics(pred, gt, align="bogus")


def test_bad_inputs_are_python_exceptions_with_depthkits_message(tmp_path):
    m = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"))
    with pytest.raises(FileNotFoundError, match="missing.png"):
        m.predict(tmp_path / "missing.png")
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    with pytest.raises(ValueError, match="notes.png"):
        m.predict(text)
    good = image_cases()[0][1].read_bytes()
    truncated = tmp_path / "cut.png"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="cut.png"):
        m.predict(truncated)
    with pytest.raises(ValueError, match="bytes of image 0"):
        m.predict(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match="uint8"):
        m.predict(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="H x W x 3"):
        m.predict(np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError, match="image 1"):
        m.predict_batch([good, 42])
    small = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), max_image_pixels=100)
    with pytest.raises(ValueError, match="pixels"):
        small.predict(np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), dtype="f16")
    with pytest.raises(ValueError, match="threads"):
        depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), threads=0)
    with pytest.raises(ValueError, match="device"):
        depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), device="tpu")
    with pytest.raises((FileNotFoundError, depthkit.DepthkitError)):
        depthkit.DepthAnything.from_pretrained(str(tmp_path / "no-such-model"))
    broken = tmp_path / "broken-model"
    broken.mkdir()
    (broken / "config.json").write_text("{ not json")
    (broken / "model.safetensors").write_bytes(b"")
    with pytest.raises(depthkit.DepthkitError, match="config.json"):
        depthkit.DepthAnything.from_pretrained(broken)
    assert issubclass(depthkit.DepthkitError, Exception)


def test_the_gil_is_released_while_depth_is_computed():
    m = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), threads=1)
    image = np.asarray(Image.open(image_cases()[0][1]).convert("RGB"))
    big = np.ascontiguousarray(np.tile(image, (2, 2, 1)))
    ticks = []
    stop = threading.Event()

    def tick():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=tick)
    t.start()
    start = time.perf_counter()
    m.predict_batch([big] * 3)
    end = time.perf_counter()
    stop.set()
    t.join()
    during = [x for x in ticks if start < x < end]
    # With the GIL held for the whole call, the ticker could not run at all in between.
    assert len(during) >= 0.25 * (end - start) / 0.0011, (len(during), end - start)


def test_ctrl_c_interrupts_a_long_batch():
    m = depthkit.DepthAnything.from_pretrained(model_dir("tiny-relative"), threads=1)
    image = image_cases()[0][1]
    # Python installs its Ctrl-C handler only where SIGINT is not ignored, and a process
    # started in the background by a non-interactive shell inherits it ignored.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        timer = threading.Timer(0.3, lambda: signal.raise_signal(signal.SIGINT))
        start = time.perf_counter()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            m.predict_batch([image] * 2000, batch_size=1)
        assert time.perf_counter() - start < 30
    finally:
        signal.signal(signal.SIGINT, previous)
