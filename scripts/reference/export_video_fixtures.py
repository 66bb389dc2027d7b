#!/usr/bin/env python3
"""Export the fixtures of depthkit's video protocol (`crates/depthkit/src/eval/video.rs`,
`temporal.rs`, `data/sequence.rs`): a small sequence with exact depth and poses, two sets of
predictions, and what numpy computes for them.

Run from the repository root (nothing is downloaded):

    /work/pyref/bin/python scripts/reference/export_video_fixtures.py \
        [--vda-eval-tae PATH/TO/Video-Depth-Anything/benchmark/eval/eval_tae.py]

It writes `crates/depthkit/tests/fixtures/video/`:

- `seq/`: `sequence.json` (depthkit's sequence format, docs/video.md) and 6 frames of 40 x 30
  pixels in DIODE's files: a box room 4 x 2.6 x 5 m with one wall missing (those pixels look
  out into nothing: depth 0, mask 0), depth by exact ray-plane intersection here in numpy
  (not by depthkit's renderer), seen by a camera that moves 3 cm and turns 0.02 rad per frame.
  The images are a hash of the depth (any RGB will do: the tests read only depth).
- `pred_disparity/`: one `<stem>.npy` per frame, a relative model's disparity: `a_f / depth +
  b` with a per-frame scale `a_f` (±8 %), multiplicative noise (2 %), and 0.01 where there is
  no depth.
- `pred_exact/`: the exact depth itself, as depth; where the ground truth has none, the depth
  of the missing wall (so the prediction is a whole, consistent scene).
- `expected.json`: for each prediction set, under depthkit's documented video protocol with
  the range [0.6, 350] m: the one least-squares fit per sequence (`lsq-disparity` for the
  disparity, `none` for the exact depth), every frame's AbsRel and δ1, their means, and the
  TAE as Video Depth Anything's benchmark defines it (`eval_tae.py`, `tae_torch`/`eval_TAE`),
  reimplemented here with numpy: unproject with the frame's aligned depth, move with
  inv(P_next) @ P_this, project, round half to even, scatter (the last pixel in row-major order
  wins), mean |D_next - D_proj| / D_next where both are > 0 and the next frame's mask is set;
  both directions, sum / (2 (N - 1)) x 100.

With `--vda-eval-tae`, the official `tae_torch` (torch, float64) is run on every pair too and
must agree with the numpy value to 1e-12; `manifest.json` records whether that was done and the
file's sha256 (Video-Depth-Anything commit 4f5ae23172ba60fd7bc11ef671cca678842c7072 when the
fixtures were made). matplotlib, which that file imports but `tae_torch` does not use, is
replaced by an empty module.

The output is deterministic (fixed seeds, no timestamps).
"""

import argparse
import hashlib
import importlib.util
import json
import os
import platform
import sys
import types

import numpy as np
import PIL
from PIL import Image

OUT = os.path.join("crates", "depthkit", "tests", "fixtures", "video")
SEED = 20260501
W, H, FRAMES = 40, 30, 6
FX, FY = 34.0, 33.0
CX, CY = (W - 1) / 2 + 0.3, (H - 1) / 2 - 0.2
RANGE = (0.6, 350.0)
STEM = "00000_00000_indoors"


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def pose(f):
    """Camera-to-world of frame f: world y points down, the room spans x 0..4, y -2.6..0, z 0..5."""
    r = rot_y(0.3 + 0.02 * f) @ rot_x(-0.05 + 0.004 * f)
    t = np.array([1.2 + 0.03 * f, -1.5 + 0.004 * f, 1.0 + 0.02 * f])
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = r, t
    return p


# Planes n . x = d (world), the room's inside; the wall x = 4 is missing.
PLANES = [
    (np.array([0.0, 1.0, 0.0]), 0.0),    # floor (y down: y = 0)
    (np.array([0.0, 1.0, 0.0]), -2.6),   # ceiling
    (np.array([1.0, 0.0, 0.0]), 0.0),    # wall x = 0
    (np.array([0.0, 0.0, 1.0]), 0.0),    # wall z = 0
    (np.array([0.0, 0.0, 1.0]), 5.0),    # wall z = 5
]
MISSING_WALL = (np.array([1.0, 0.0, 0.0]), 4.0)


def render(p, planes):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], -1)  # z = 1
    rays = rays_cam @ p[:3, :3].T
    o = p[:3, 3]
    best = np.full((H, W), np.inf)
    for n, d in planes:
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - o @ n) / denom
        hit = o[None, None, :] + t[..., None] * rays
        inside = (
            (hit[..., 0] >= -1e-9) & (hit[..., 0] <= 4.0 + 1e-9)
            & (hit[..., 1] >= -2.6 - 1e-9) & (hit[..., 1] <= 1e-9)
            & (hit[..., 2] >= -1e-9) & (hit[..., 2] <= 5.0 + 1e-9)
        )
        ok = (t > 1e-6) & inside & np.isfinite(t)
        best = np.where(ok & (t < best), t, best)
    mask = np.isfinite(best)
    # The ray's z component is 1 in the camera frame, so t is the z-depth.
    depth = np.where(mask, best, 0.0).astype(np.float32)
    return depth, mask.astype(np.float32)


def save_npy(path, a):
    np.save(path, np.ascontiguousarray(a))


def reciprocal(x):
    out = np.full_like(x, np.inf)
    pos = x > 0
    out[pos] = 1.0 / x[pos]
    out[np.isnan(x)] = np.nan
    return out


def video_fit(preds, gts, masks, kind, alignment):
    """depthkit's alignment (docs/evaluation.md) over all frames at once; aligned depth as f32."""
    x_all = np.concatenate([p.ravel() for p in preds]).astype(np.float64)
    g_all = np.concatenate([g.ravel() for g in gts]).astype(np.float64)
    m_all = np.concatenate([m.ravel() for m in masks]) > 0
    lo, hi = RANGE
    valid = m_all & np.isfinite(g_all) & (g_all >= lo) & (g_all <= hi)
    if alignment == "none":
        depth = x_all if kind == "depth" else reciprocal(x_all)
        s, t = 1.0, 0.0
    else:
        assert alignment == "lsq-disparity"
        x = x_all if kind == "disparity" else reciprocal(x_all)
        fit = valid & np.isfinite(x)
        a = np.stack([x[fit], np.ones(fit.sum())], 1)
        (s, t), *_ = np.linalg.lstsq(a, 1.0 / g_all[fit], rcond=None)
        depth = reciprocal(s * x + t)
    depth = np.where(np.isnan(depth), lo, depth)
    depth = np.clip(depth, lo, hi).astype(np.float32)
    return float(s), float(t), np.split(depth, len(preds)), np.split(valid, len(preds))


def frame_metrics(pred, gt, valid):
    p, g = pred.ravel()[valid].astype(np.float64), gt.ravel()[valid].astype(np.float64)
    abs_rel = float(np.mean(np.abs(p - g) / g))
    d1 = float(np.mean(np.maximum(p / g, g / p) < 1.25))
    return abs_rel, d1


def tae_pair(d1, d2, t21, mask2):
    """One direction, as eval_tae.py's tae_torch, in numpy (float64)."""
    z = d1.astype(np.float64).reshape(H, W)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pts = np.stack([((u - CX) * z / FX).ravel(), ((v - CY) * z / FY).ravel(), z.ravel()], 1)
    q = pts @ t21[:3, :3].T + t21[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        pu = np.round(q[:, 0] * FX / q[:, 2] + CX)
        pv = np.round(q[:, 1] * FY / q[:, 2] + CY)
    ok = np.isfinite(pu) & np.isfinite(pv) & (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
    proj = np.zeros(H * W)
    idx = (pv[ok] * W + pu[ok]).astype(np.int64)
    # The last write wins, explicitly (numpy does not promise an order for repeated indices).
    last = {}
    for k, val in zip(idx.tolist(), q[ok, 2].tolist()):
        last[k] = val
    for k, val in last.items():
        proj[k] = val
    d2 = d2.astype(np.float64).ravel()
    sel = (proj > 0) & (d2 > 0) & mask2.ravel()
    if not sel.any():
        return 0.0
    return float(np.mean(np.abs(d2[sel] - proj[sel]) / d2[sel]))


def official_tae_pair(module, d1, d2, t21, mask2):
    import torch
    k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])
    r = torch.from_numpy(t21[:3, :3].copy())
    return float(module.tae_torch(
        torch.from_numpy(d1.astype(np.float64).reshape(H, W)),
        torch.from_numpy(d2.astype(np.float64).reshape(H, W)),
        r, t21[:3, 3].copy(), k, torch.from_numpy(mask2.reshape(H, W).copy()),
    ))


def load_official(path):
    for name in ["matplotlib", "matplotlib.pyplot"]:
        sys.modules.setdefault(name, types.ModuleType(name))
    spec = importlib.util.spec_from_file_location("vda_eval_tae", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tae(depths, masks, poses, official):
    total = 0.0
    for i in range(len(depths) - 1):
        t21 = np.linalg.inv(poses[i + 1]) @ poses[i]
        t12 = np.linalg.inv(t21)
        e1 = tae_pair(depths[i], depths[i + 1], t21, masks[i + 1])
        e2 = tae_pair(depths[i + 1], depths[i], t12, masks[i])
        if official is not None:
            for mine, args in [(e1, (depths[i], depths[i + 1], t21, masks[i + 1])),
                               (e2, (depths[i + 1], depths[i], t12, masks[i]))]:
                theirs = official_tae_pair(official, *args)
                assert abs(mine - theirs) <= 1e-12, (mine, theirs)
        total += e1 + e2
    return 100.0 * total / (2 * (len(depths) - 1))


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--vda-eval-tae", help="Video-Depth-Anything's benchmark/eval/eval_tae.py")
    args = ap.parse_args()
    official = load_official(args.vda_eval_tae) if args.vda_eval_tae else None
    rng = np.random.default_rng(SEED)
    seq_dir = os.path.join(args.out, "seq")
    for d in ["seq", "pred_disparity", "pred_exact"]:
        os.makedirs(os.path.join(args.out, d), exist_ok=True)
    poses = [pose(f) for f in range(FRAMES)]
    gts, masks, disp, exact, frames = [], [], [], [], []
    for f in range(FRAMES):
        stem = f"{STEM}_{f:04d}"
        depth, mask = render(poses[f], PLANES)
        closed, _ = render(poses[f], PLANES + [MISSING_WALL])
        rgb = np.stack([(depth * 40) % 256, (depth * 97) % 256, mask * 200], -1).astype(np.uint8)
        Image.fromarray(rgb, "RGB").save(os.path.join(seq_dir, f"{stem}.png"))
        save_npy(os.path.join(seq_dir, f"{stem}_depth.npy"), depth[..., None])
        save_npy(os.path.join(seq_dir, f"{stem}_depth_mask.npy"), mask)
        scale = 1.0 + rng.uniform(-0.08, 0.08)
        noise = 1.0 + 0.02 * rng.standard_normal((H, W))
        with np.errstate(divide="ignore"):
            d = np.where(mask > 0, scale * 2.0 / np.maximum(depth, 1e-6) * noise + 0.05, 0.01)
        disp.append(d.astype(np.float32))
        exact.append(closed)
        save_npy(os.path.join(args.out, "pred_disparity", f"{stem}.npy"), disp[-1])
        save_npy(os.path.join(args.out, "pred_exact", f"{stem}.npy"), exact[-1])
        gts.append(depth)
        masks.append(mask)
        frames.append({
            "stem": stem,
            "image": f"{stem}.png",
            "depth": f"{stem}_depth.npy",
            "mask": f"{stem}_depth_mask.npy",
            "camera_to_world": poses[f].tolist(),
        })
    seq = {
        "format": "depthkit-sequence",
        "version": 1,
        "software": "depthkit",
        "domain": "indoors",
        "width": W,
        "height": H,
        "K": [[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]],
        "pose": "camera_to_world",
        "camera_axes": "x right, y down, z forward (OpenCV)",
        "world_axes": "fixed per scene, metres: x and z horizontal, y pointing down",
        "depth": "z-depth in metres along the optical axis; 0 where the mask is 0",
        "frames": frames,
    }
    with open(os.path.join(seq_dir, "sequence.json"), "w") as fh:
        json.dump(seq, fh, indent=1)
        fh.write("\n")

    expected = {"range": {"min": RANGE[0], "max": RANGE[1]}}
    for name, preds, kind, alignment in [("disparity", disp, "disparity", "lsq-disparity"),
                                         ("exact", exact, "depth", "none")]:
        s, t, depths, valids = video_fit(preds, gts, masks, kind, alignment)
        per_frame = [frame_metrics(d, g, v) for d, g, v in zip(depths, gts, valids)]
        dk_masks = [(m > 0).ravel() for m in masks]
        value = tae([d.ravel() for d in depths], dk_masks, poses, official)
        expected[name] = {
            "pred_kind": kind,
            "alignment": alignment,
            "scale": s,
            "shift": t,
            "abs_rel": [a for a, _ in per_frame],
            "d1": [d for _, d in per_frame],
            "mean_abs_rel": float(np.mean([a for a, _ in per_frame])),
            "tae": value,
        }
        print(f"{name}: scale {s:.6g} shift {t:.6g} mean AbsRel "
              f"{expected[name]['mean_abs_rel']:.5f} TAE {value:.5f}")
    with open(os.path.join(args.out, "expected.json"), "w") as fh:
        json.dump(expected, fh, indent=1)
        fh.write("\n")

    files = {}
    for root, _, names in os.walk(args.out):
        for n in sorted(names):
            if n == "manifest.json":
                continue
            p = os.path.join(root, n)
            files[os.path.relpath(p, args.out)] = sha256(p)
    manifest = {
        "script": "scripts/reference/export_video_fixtures.py",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pillow": PIL.__version__,
        "seed": SEED,
        "official_tae_torch_checked": official is not None,
        "official_eval_tae_sha256": sha256(args.vda_eval_tae) if official is not None else None,
        "video_depth_anything_commit": "4f5ae23172ba60fd7bc11ef671cca678842c7072",
        "files": dict(sorted(files.items())),
    }
    with open(os.path.join(args.out, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=1)
        fh.write("\n")


if __name__ == "__main__":
    main()
