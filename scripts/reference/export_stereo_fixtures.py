#!/usr/bin/env python3
"""Export the fixtures of depthkit's stereo module (`crates/depthkit/src/stereo`).

Run from the repository root (scikit-image ships the data; nothing is downloaded):

    /work/pyref/bin/python scripts/reference/export_stereo_fixtures.py

It writes `crates/depthkit/tests/fixtures/stereo/`:

- `motorcycle/`: a 384 x 224 crop (columns 236..620, rows 100..324) of the Middlebury 2014
  Motorcycle pair as scikit-image ships it (`skimage.data.stereo_motorcycle()`: the
  default-exposure images downsampled by 4 with `downscale_local_mean`, and their ground
  truth): `im0.png` / `im1.png` (grey, Pillow's `convert("L")`), `disp0.png` (the ground
  truth as a 16-bit PNG, `round(d * 256)`, 0 where unknown: a full PFM would be 340 kB; its
  first 64 columns are blanked, as their matches may lie left of the right crop), and
  `calib.txt` in the Middlebury format with scikit-image's quarter-size calibration (focal
  length 994.978 px, baseline 193.001 mm, doffs 31.086 px; ndisp 70 = 280 / 4).
- `metrics/`: `pred.pfm`, `gt.pfm` (37 x 23 random disparities with infinite holes, values
  beyond the range) and `mask.png` (0 / 128 / 255), with `expected.json`: the metrics computed
  here with numpy, as MiddEval3's `evaldisp` defines them (docs/stereo.md), with and without
  the mask and the range clip.
- `manifest.json`: versions, seeds, the sha256 and size of every file, and the metrics of
  OpenCV's StereoSGBM on the crop (MODE_SGBM and MODE_HH, blockSize 3, its documented
  parameters, as `scripts/bench/compare_stereo.py` runs it), which the tests compare with.

The output is deterministic (fixed seeds, no timestamps).
"""

import hashlib
import json
import os
import platform
import sys

import numpy as np
import PIL
import skimage
from PIL import Image
from skimage import data

OUT = os.path.join("crates", "depthkit", "tests", "fixtures", "stereo")
CROP_X = (236, 620)
# Columns of the crop without ground truth: disparities reach 60, so their matches could lie
# outside the right image's crop.
BLANK = 64
CROP_Y = (100, 324)
SEED_METRICS = 20261221
F32 = np.float32


def write_pfm(path, disp):
    """Pf, little-endian, rows bottom to top (Middlebury's layout)."""
    h, w = disp.shape
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1\n" % (w, h))
        f.write(np.ascontiguousarray(disp[::-1].astype("<f4")).tobytes())


def metrics(pred, gt, mask=None, max_disp=None):
    """MiddEval3 evaldisp: evaluated = finite gt (and mask == 255); holes count as bad."""
    pred = pred.astype(np.float64)
    gt = gt.astype(np.float64)
    evaluated = np.isfinite(gt)
    if mask is not None:
        evaluated &= mask == 255
    n = int(evaluated.sum())
    d = pred[evaluated]
    g = gt[evaluated]
    valid = np.isfinite(d)
    invalid = int((~valid).sum())
    d = d[valid]
    g = g[valid]
    if max_disp is not None:
        d = np.clip(d, 0.0, max_disp)
    err = np.abs(d - g)
    out = {
        "evaluated": n,
        "invalid_pct": 100.0 * invalid / n,
        "avg_err": float(err.mean()),
        "rms": float(np.sqrt((err**2).mean())),
    }
    for t, name in [(1.0, "bad_1"), (2.0, "bad_2"), (4.0, "bad_4")]:
        out[name] = 100.0 * (int((err > t).sum()) + invalid) / n
    return out


def motorcycle():
    left, right, disp = data.stereo_motorcycle()
    (x0, x1), (y0, y1) = CROP_X, CROP_Y
    dir_ = os.path.join(OUT, "motorcycle")
    os.makedirs(dir_, exist_ok=True)
    for name, img in [("im0.png", left), ("im1.png", right)]:
        grey = Image.fromarray(img).convert("L").crop((x0, y0, x1, y1))
        grey.save(os.path.join(dir_, name), optimize=True)
    gt = disp[y0:y1, x0:x1].astype(np.float64)
    assert np.nanmax(np.where(np.isfinite(gt), gt, np.nan)) < BLANK
    gt[:, :BLANK] = np.inf
    known = np.isfinite(gt)
    q = np.where(known, np.round(np.where(known, gt, 0) * 256.0), 0).astype(np.uint16)
    assert q[known].min() > 0, "a known disparity would read as unknown"
    Image.fromarray(q).save(os.path.join(dir_, "disp0.png"), optimize=True)
    w, h = x1 - x0, y1 - y0
    # scikit-image's quarter-size calibration (its stereo_motorcycle docstring); cx is the
    # principal point of the crop.
    f, cx, cy, doffs = 994.978, 311.193 - x0, 254.877 - y0, 31.086
    calib = (
        f"cam0=[{f} 0 {cx:.3f}; 0 {f} {cy:.3f}; 0 0 1]\n"
        f"cam1=[{f} 0 {cx + doffs:.3f}; 0 {f} {cy:.3f}; 0 0 1]\n"
        f"doffs={doffs}\nbaseline=193.001\nwidth={w}\nheight={h}\nndisp=70\n"
    )
    with open(os.path.join(dir_, "calib.txt"), "w") as fh:
        fh.write(calib)
    g = gt[known]
    opencv = {}
    try:
        import cv2

        grey = [np.asarray(Image.open(os.path.join(dir_, n))) for n in ("im0.png", "im1.png")]
        gt32 = np.where(known, gt, np.inf).astype(F32)
        for name, mode in [("SGBM", cv2.STEREO_SGBM_MODE_SGBM), ("HH", cv2.STEREO_SGBM_MODE_HH)]:
            bs = 3
            m = cv2.StereoSGBM_create(0, 80, bs, P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=1,
                                      uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=mode)
            raw = m.compute(grey[0], grey[1])
            d = np.where(raw < 0, np.inf, raw / 16.0).astype(F32)
            opencv[f"{name}_bs3"] = metrics(d, gt32, None, 80.0)
        opencv["version"] = cv2.__version__
    except ImportError:
        opencv = None
    return {
        "opencv_stereo_sgbm": opencv,
        "source": "skimage.data.stereo_motorcycle() (Middlebury 2014 Motorcycle, 1/4 size)",
        "crop": {"x": list(CROP_X), "y": list(CROP_Y)},
        "gt_known": int(known.sum()),
        "gt_range": [float(g.min()), float(g.max())],
        "gt_png_scale": 256,
        "gt_blank_columns": BLANK,
    }


def metric_cases():
    rng = np.random.default_rng(SEED_METRICS)
    h, w = 23, 37
    gt = rng.uniform(0.0, 60.0, (h, w)).astype(F32)
    gt[rng.random((h, w)) < 0.1] = np.inf
    noise = rng.choice([0.2, 0.8, 1.5, 3.0, 6.0], (h, w)) * rng.choice([-1, 1], (h, w))
    pred = (gt + noise).astype(F32)
    pred[~np.isfinite(gt)] = rng.uniform(0, 60, int((~np.isfinite(gt)).sum()))
    pred[rng.random((h, w)) < 0.08] = np.inf
    pred[0, :5] = [-3.0, 75.0, 64.5, -0.5, 70.0]  # outside [0, 64]: the clip matters
    gt[0, :5] = [0.5, 63.0, 62.0, 1.0, 60.0]
    mask = rng.choice(np.array([0, 128, 255], np.uint8), (h, w), p=[0.1, 0.2, 0.7])
    dir_ = os.path.join(OUT, "metrics")
    os.makedirs(dir_, exist_ok=True)
    write_pfm(os.path.join(dir_, "pred.pfm"), pred)
    write_pfm(os.path.join(dir_, "gt.pfm"), gt)
    Image.fromarray(mask).save(os.path.join(dir_, "mask.png"))
    expected = {
        "all": metrics(pred, gt),
        "mask": metrics(pred, gt, mask),
        "mask_clip64": metrics(pred, gt, mask, 64.0),
        "clip64": metrics(pred, gt, None, 64.0),
    }
    with open(os.path.join(dir_, "expected.json"), "w") as fh:
        json.dump(expected, fh, indent=1, sort_keys=True)
        fh.write("\n")
    return {"seed": SEED_METRICS, "size": [h, w]}


def main():
    os.makedirs(OUT, exist_ok=True)
    manifest = {
        "script": "scripts/reference/export_stereo_fixtures.py",
        "versions": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "scikit-image": skimage.__version__,
            "pillow": PIL.__version__,
        },
        "platform": platform.platform(),
        "motorcycle": motorcycle(),
        "metrics": metric_cases(),
    }
    files = {}
    for root, _, names in os.walk(OUT):
        for name in sorted(names):
            if name == "manifest.json":
                continue
            p = os.path.join(root, name)
            with open(p, "rb") as fh:
                b = fh.read()
            files[os.path.relpath(p, OUT)] = {"bytes": len(b), "sha256": hashlib.sha256(b).hexdigest()}
    manifest["files"] = dict(sorted(files.items()))
    with open(os.path.join(OUT, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=1, sort_keys=True)
        fh.write("\n")
    total = sum(f["bytes"] for f in files.values())
    print(f"wrote {len(files)} files, {total} bytes, under {OUT}")


if __name__ == "__main__":
    main()
