#!/usr/bin/env python3
"""Export the DIODE preprocessing fixtures for depthkit's parity test (tests/data.rs).

Writes a tiny DIODE-format tree (64x48 images, float32 depth [H, W, 1], float32 masks [H, W])
and the reference outputs of depthkit's *fixed* training definition, computed with numpy and
OpenCV, to crates/depthkit/tests/fixtures/diode/:

    data/val/{indoors,outdoor}/scene_XXXXX/scan_XXXXX/<stem>{.png,_depth.npy,_depth_mask.npy}
    reference/<stem>_<W>x<H>_{image,target,mask}.npy
    manifest.json   (versions, seed, cases, per-sample max depth, tutorial comparison)

The definition (see crates/depthkit/src/data/mod.rs):
  image  = cv2.resize(float32(RGB), (W, H), INTER_LINEAR) / 255, channel-first
  m      = min(300, np.percentile(depth, 99))                       # all pixels, linear
  t      = clip(log(clip(depth, 0.1, m)), 0.1, log(m))              # used on valid pixels only
  num    = cv2.resize(where(valid, t, 0), INTER_LINEAR); den = cv2.resize(float(valid), INTER_LINEAR)
  mask   = den >= 0.5;  target = where(mask, num / den, 0)

Deterministic: numpy's default_rng(SEED), cv2 single-threaded, PNGs written by cv2.
Run:  /work/pyref/bin/python scripts/reference/export_diode_fixtures.py
"""

import json
import os
import platform
import shutil
import sys

import cv2
import numpy as np

SEED = 20240607
SRC_W, SRC_H = 64, 48
ROOT = os.path.join(os.path.dirname(__file__), "..", "..", "crates", "depthkit", "tests", "fixtures", "diode")


def reference(img_path, depth_path, mask_path, out_w, out_h):
    """depthkit's training definition, in numpy/cv2. Returns (image CHW, target HW, mask HW, m)."""
    bgr = cv2.imread(img_path, cv2.IMREAD_COLOR)
    rgb = np.ascontiguousarray(bgr[:, :, ::-1]).astype(np.float32)
    image = cv2.resize(rgb, (out_w, out_h), interpolation=cv2.INTER_LINEAR) / 255
    image = np.ascontiguousarray(image.transpose(2, 0, 1)).astype(np.float32)
    depth = np.load(depth_path).squeeze()
    valid = np.load(mask_path) > 0
    p99 = np.percentile(depth, 99)
    m = np.float32(min(np.float32(300), p99))
    t = np.clip(np.log(np.clip(depth, np.float32(0.1), m)), np.float32(0.1), np.log(m))
    tv = np.where(valid, t, np.float32(0)).astype(np.float32)
    v = valid.astype(np.float32)
    num = cv2.resize(tv, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    den = cv2.resize(v, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
    mask = den >= np.float32(0.5)
    target = np.where(mask, num / np.where(mask, den, np.float32(1)), np.float32(0)).astype(np.float32)
    return image, target, mask.astype(np.float32), float(m)


def tutorial_image(img_path, out_w, out_h):
    """The tutorial's image path: resize the uint8 image, then divide."""
    img = cv2.cvtColor(cv2.imread(img_path), cv2.COLOR_BGR2RGB)
    return cv2.resize(img, (out_w, out_h)).transpose(2, 0, 1) / 255.0


def smooth_field(rng, h, w, scale):
    """A smooth random field: a few random sinusoids."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    f = np.zeros((h, w))
    for _ in range(4):
        a, b, ph = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, 6.28)
        f += np.sin((a * xx + b * yy) / scale + ph)
    return f / 4


def make_sample(rng, kind):
    h, w = SRC_H, SRC_W
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([
        128 + 100 * smooth_field(rng, h, w, 6),
        128 + 100 * smooth_field(rng, h, w, 4),
        128 + 100 * smooth_field(rng, h, w, 9),
    ], axis=2) + rng.normal(0, 12, (h, w, 3))
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    valid = np.ones((h, w), bool)
    if kind == "indoors":
        # A room-like ramp 0.6..9 m with a box, an invalid blob holding garbage, scattered dropouts.
        depth = 0.6 + 8.4 * (1 - yy / h) ** 1.5 + 0.3 * smooth_field(rng, h, w, 5)
        depth[10:30, 20:40] = 1.5 + 0.02 * xx[10:30, 20:40]
        blob = (xx - 48) ** 2 / 60 + (yy - 12) ** 2 / 30 < 1
        valid &= ~blob
        depth[blob] = 5000.0
        drop = rng.random((h, w)) < 0.03
        valid &= ~drop
        depth[drop] = 0.0
    elif kind == "outdoor":
        # Sky (invalid, depth 0) above a horizon; ground 3..600 m so that P99 > 300 and m = 300.
        horizon = 14 + 3 * np.sin(xx[0] / 7)
        sky = yy < horizon[None, :]
        ground = 3.0 + 600.0 * np.exp(-(yy - horizon[None, :]) / 5.0)
        depth = np.where(sky, 0.0, ground)
        depth[20:40, 5:15] = 25.0 + 0.5 * yy[20:40, 5:15]
        valid &= ~sky
        far = depth > 350.0
        valid &= ~far
        depth[far] = 0.0
        depth[sky] = 0.0
    else:  # "close": mostly below e^0.1 m, exercising the log-space lower clip; no invalid pixel
        depth = 0.05 + 1.6 * (xx / w) + 0.05 * smooth_field(rng, h, w, 3)
        depth[:, :3] = 0.0
    depth = depth.astype(np.float32)
    mask = valid.astype(np.float32)
    return img, depth, mask


def main():
    cv2.setNumThreads(1)
    rng = np.random.default_rng(SEED)
    if os.path.isdir(ROOT):
        shutil.rmtree(ROOT)
    samples = [
        ("indoors", 0, 0, "00000_00000_indoors_000_000", "indoors"),
        ("indoors", 0, 0, "00000_00000_indoors_001_000", "close"),
        ("outdoor", 1, 1, "00001_00001_outdoor_000_000", "outdoor"),
    ]
    # (out_w, out_h): DIODE-like 4x/3x downscale, a non-integer downscale, an upscale.
    cases = [(16, 16), (28, 20), (72, 56)]
    manifest = {
        "generator": "scripts/reference/export_diode_fixtures.py",
        "seed": SEED,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "source_size": [SRC_W, SRC_H],
        "cases": [],
        "samples": [],
    }
    for domain, scene, scan, stem, kind in samples:
        d = os.path.join(ROOT, "data", "val", domain, f"scene_{scene:05d}", f"scan_{scan:05d}")
        os.makedirs(d, exist_ok=True)
        img, depth, mask = make_sample(rng, kind)
        ip = os.path.join(d, stem + ".png")
        dp = os.path.join(d, stem + "_depth.npy")
        mp = os.path.join(d, stem + "_depth_mask.npy")
        cv2.imwrite(ip, img[:, :, ::-1])
        np.save(dp, depth[:, :, None])
        np.save(mp, mask)
        entry = {"stem": stem, "domain": domain, "kind": kind, "valid_pixels": int((mask > 0).sum())}
        for (w, h) in cases:
            if (w, h) == (72, 56) and kind != "indoors":
                continue
            image, target, rmask, m = reference(ip, dp, mp, w, h)
            entry["max_depth"] = m
            rd = os.path.join(ROOT, "reference")
            os.makedirs(rd, exist_ok=True)
            base = os.path.join(rd, f"{stem}_{w}x{h}")
            np.save(base + "_image.npy", image)
            np.save(base + "_target.npy", target)
            np.save(base + "_mask.npy", rmask)
            tut = tutorial_image(ip, w, h)
            manifest["cases"].append({
                "stem": stem, "width": w, "height": h,
                "valid_out": int(rmask.sum()),
                "tutorial_image_max_abs_diff": float(np.abs(tut - image).max()),
            })
        manifest["samples"].append(entry)
    with open(os.path.join(ROOT, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
        f.write("\n")
    total = sum(os.path.getsize(os.path.join(dp_, fn)) for dp_, _, fns in os.walk(ROOT) for fn in fns)
    print(f"wrote {ROOT} ({total} bytes)", file=sys.stderr)


if __name__ == "__main__":
    main()
