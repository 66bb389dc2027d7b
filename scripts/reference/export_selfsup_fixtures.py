"""Export the fixtures of depthkit's grid sampling op and self-supervised stereo loss.

Two parts, both written from scratch here in PyTorch:

* `grid_sample.safetensors`: `torch.nn.functional.grid_sample(mode="bilinear")` on odd shapes,
  for padding_mode "zeros" and "border" and align_corners True and False, in float32 and
  float64: the input, the grid (coordinates in [-1.3, 1.3], some outside the image), the output,
  and the gradients of `sum(output * weights)` with respect to the input and the grid.
* `loss.safetensors`: Monodepth's loss (Godard et al., CVPR 2017; the released TensorFlow code,
  mrharicot/monodepth at b76bee4, `monodepth_model.py` and `bilinear_sampler.py`, read for the
  details, reimplemented here) on a batch of two 24 x 32 stereo pairs with predicted
  disparities at four scales (24 x 32, 12 x 16, 6 x 8, 3 x 4) for both views: the total, its
  three terms, and the gradients of the total with respect to every disparity and to both
  images, in float32 and float64. The smoothness term is the paper's (x and y); the released
  code averages only x (see docs/self-supervised.md).

The script checks (assert) that Monodepth's own 1-D sampler (pad one pixel of zeros, clamp the
coordinate into the pad, x + offset * width) equals grid_sample(padding_mode="zeros",
align_corners=True) with the grid depthkit builds, which is why depthkit uses that mode.

Inputs come from numpy's PCG64 with fixed seeds (float64, cast to float32 for the float32
cases); torch runs on one thread. Two runs give byte-identical files.

    /work/pyref/bin/python scripts/reference/export_selfsup_fixtures.py [--out DIR]

Default output: crates/depthkit/tests/fixtures/selfsup/ (rewritten on each run).
"""

import argparse
import hashlib
import json
import platform
import shutil
from pathlib import Path

import numpy as np
import safetensors
import safetensors.torch
import torch
import torch.nn.functional as F

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/depthkit/tests/fixtures/selfsup"

SEED_GRID = 20261222
SEED_LOSS = 20261223
TORCH_THREADS = 1

# The paper's weights: appearance 1, smoothness 0.1 (divided by the scale factor r), left-right 1.
ALPHA, W_AP, W_DS, W_LR = 0.85, 1.0, 0.1, 1.0
GRID_MODES = [("zeros", True), ("zeros", False), ("border", True), ("border", False)]
BATCH, HEIGHT, WIDTH = 2, 24, 32
FACTORS = [1, 2, 4, 8]


def grid_cases(rng):
    """grid_sample on input [2, 3, 5, 7] and grid [2, 4, 6, 2] in every mode and dtype."""
    out = {}
    x64 = rng.uniform(-1.0, 1.0, size=(2, 3, 5, 7))
    g64 = rng.uniform(-1.3, 1.3, size=(2, 4, 6, 2))
    w64 = rng.uniform(-0.5, 0.5, size=(2, 3, 4, 6))
    out["input"] = torch.from_numpy(x64)
    out["grid"] = torch.from_numpy(g64)
    out["weights"] = torch.from_numpy(w64)
    for padding, ac in GRID_MODES:
        for dtype, name in [(torch.float32, "f32"), (torch.float64, "f64")]:
            x = torch.from_numpy(x64).to(dtype).requires_grad_(True)
            g = torch.from_numpy(g64).to(dtype).requires_grad_(True)
            y = F.grid_sample(x, g, mode="bilinear", padding_mode=padding, align_corners=ac)
            (y * torch.from_numpy(w64).to(dtype)).sum().backward()
            key = f"{name}.{padding}.{'ac' if ac else 'noac'}"
            out[f"{key}.output"] = y.detach()
            out[f"{key}.grad_input"] = x.grad
            out[f"{key}.grad_grid"] = g.grad
    return out


def warp(image, shift, padding="zeros"):
    """`image` sampled at x + shift * w along its rows (shift [b, 1, h, w], fractions of w)."""
    b, _, h, w = image.shape
    base_x = torch.tensor([2.0 * x / (w - 1) - 1.0 for x in range(w)], dtype=torch.float64)
    base_y = torch.tensor([2.0 * y / (h - 1) - 1.0 for y in range(h)], dtype=torch.float64)
    gx = shift[:, 0] * (2.0 * w / (w - 1)) + base_x.to(image.dtype).view(1, 1, w)
    gy = base_y.to(image.dtype).view(1, h, 1).expand(b, h, w)
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode=padding, align_corners=True)


def monodepth_sampler(image, offset):
    """bilinear_sampler_1d_h(wrap_mode="border") of the Monodepth code, rewritten in torch."""
    b, c, h, w = image.shape
    im = F.pad(image, (1, 1, 1, 1))  # one pixel of zeros
    x = torch.arange(w, dtype=image.dtype).view(1, 1, w) + offset[:, 0] * w + 1.0
    x = x.clamp(0.0, w + 1.0)
    x0 = x.floor()
    x1 = torch.minimum(x0 + 1.0, torch.tensor(w + 1.0, dtype=image.dtype))
    rows = im[:, :, 1 : h + 1, :]  # y + 1 in the padded image
    idx0 = x0.long().unsqueeze(1).expand(b, c, h, w)
    idx1 = x1.long().unsqueeze(1).expand(b, c, h, w)
    p0, p1 = rows.gather(3, idx0), rows.gather(3, idx1)
    return ((x0 + 1.0 - x).unsqueeze(1)) * p0 + ((x - x0).unsqueeze(1)) * p1


def dssim(x, y):
    c1, c2 = 0.01**2, 0.03**2
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    d = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def smoothness(disp, img):
    def gx(t):
        return t[:, :, :, :-1] - t[:, :, :, 1:]

    def gy(t):
        return t[:, :, :-1, :] - t[:, :, 1:, :]

    wx = torch.exp(-gx(img).abs().mean(1, keepdim=True))
    wy = torch.exp(-gy(img).abs().mean(1, keepdim=True))
    return (gx(disp) * wx).abs().mean() + (gy(disp) * wy).abs().mean()


def monodepth_loss(left, right, disp_l, disp_r, full_res=False):
    """Monodepth's loss; with full_res, Monodepth2's multi-scale estimation (ICCV 2019, 3.3):
    each coarser disparity resized bilinearly (align_corners=False) to the images' size before
    the warps, so appearance and left-right are scored there; smoothness stays at its scale."""
    ap, ds, lr = [], [], []
    h, w = left.shape[-2:]
    for dl, dr, r in zip(disp_l, disp_r, FACTORS):
        il = left if r == 1 else F.avg_pool2d(left, r)
        ir = right if r == 1 else F.avg_pool2d(right, r)
        dl_s, dr_s, il_s, ir_s = dl, dr, il, ir
        if full_res and r > 1:
            up = lambda d: F.interpolate(d, size=(h, w), mode="bilinear", align_corners=False)
            dl, dr, il, ir = up(dl), up(dr), left, right
        left_est = warp(ir, -dl)
        right_est = warp(il, dr)
        for est, tgt in [(left_est, il), (right_est, ir)]:
            ap.append(ALPHA * dssim(est, tgt).mean() + (1 - ALPHA) * (est - tgt).abs().mean())
        ds.append(smoothness(dl_s, il_s) / r)
        ds.append(smoothness(dr_s, ir_s) / r)
        lr.append((warp(dr, -dl) - dl).abs().mean())
        lr.append((warp(dl, dr) - dr).abs().mean())
    ap, ds, lr = sum(ap), sum(ds), sum(lr)
    return W_AP * ap + W_DS * ds + W_LR * lr, ap, ds, lr


def loss_inputs(rng):
    """A textured stereo pair (the right view the left shifted by a slanted disparity, plus
    noise) and disparities near the truth, at four scales."""
    yy, xx = np.meshgrid(np.arange(HEIGHT), np.arange(WIDTH), indexing="ij")
    tex = lambda x, y, p: 0.5 + 0.25 * np.sin(0.7 * x + 0.3 * y + p) + 0.15 * np.cos(0.23 * x * y / 7 + p)
    true_px = 2.0 + 3.0 * yy / HEIGHT  # a slanted floor: 2..5 px
    left = np.stack([[tex(xx, yy, 1.1 * c + k) for c in range(3)] for k in range(BATCH)])
    right = np.stack([[tex(xx + true_px, yy, 1.1 * c + k) for c in range(3)] for k in range(BATCH)])
    left = np.clip(left + rng.normal(0, 0.02, left.shape), 0, 1)
    right = np.clip(right + rng.normal(0, 0.02, right.shape), 0, 1)
    disps = []
    for r in FACTORS:
        h, w = HEIGHT // r, WIDTH // r
        base = (true_px[::r, ::r] / WIDTH)[None, None]
        dl = base * (1 + rng.normal(0, 0.25, (BATCH, 1, h, w)))
        dr = base * (1 + rng.normal(0, 0.25, (BATCH, 1, h, w)))
        disps.append((np.abs(dl), np.abs(dr)))
    return left, right, disps


def loss_cases(rng):
    left, right, disps = loss_inputs(rng)
    out = {"left": torch.from_numpy(left), "right": torch.from_numpy(right)}
    for i, (dl, dr) in enumerate(disps):
        out[f"disp_left.{i}"] = torch.from_numpy(dl)
        out[f"disp_right.{i}"] = torch.from_numpy(dr)
    values = {}
    for dtype, name in [(torch.float32, "f32"), (torch.float64, "f64")]:
        l = torch.from_numpy(left).to(dtype).requires_grad_(True)
        r = torch.from_numpy(right).to(dtype).requires_grad_(True)
        dls = [torch.from_numpy(d).to(dtype).requires_grad_(True) for d, _ in disps]
        drs = [torch.from_numpy(d).to(dtype).requires_grad_(True) for _, d in disps]
        total, ap, ds, lr = monodepth_loss(l, r, dls, drs)
        total.backward()
        terms = [("total", total), ("appearance", ap), ("smoothness", ds), ("left_right", lr)]
        values[name] = {k: float(v.detach()) for k, v in terms}
        out[f"{name}.terms"] = torch.stack([total, ap, ds, lr]).detach()
        out[f"{name}.grad_left"] = l.grad
        out[f"{name}.grad_right"] = r.grad
        for i, (a, b) in enumerate(zip(dls, drs)):
            out[f"{name}.grad_disp_left.{i}"] = a.grad
            out[f"{name}.grad_disp_right.{i}"] = b.grad
    return out, values


def check_sampler_equivalence(rng):
    """Monodepth's sampler equals grid_sample(zeros, align_corners=True) on our grid, for
    offsets that reach past both borders."""
    img = torch.from_numpy(rng.uniform(0, 1, (2, 3, 5, 9)))
    off = torch.from_numpy(rng.uniform(-0.4, 0.4, (2, 1, 5, 9)))
    a, b = monodepth_sampler(img, off), warp(img, off)
    err = float((a - b).abs().max())
    assert err < 1e-12, err
    return err


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(TORCH_THREADS)
    torch.use_deterministic_algorithms(True)
    grid = grid_cases(np.random.default_rng(SEED_GRID))
    rng = np.random.default_rng(SEED_LOSS)
    loss, values = loss_cases(rng)
    sampler_err = check_sampler_equivalence(rng)
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    files = {}
    for fname, tensors in [("grid_sample.safetensors", grid), ("loss.safetensors", loss)]:
        path = args.out / fname
        safetensors.torch.save_file({k: v.contiguous() for k, v in sorted(tensors.items())}, str(path))
        files[fname] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest = {
        "script": "scripts/reference/export_selfsup_fixtures.py",
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
        },
        "platform": platform.platform(),
        "torch_threads": TORCH_THREADS,
        "seeds": {"grid_sample": SEED_GRID, "loss": SEED_LOSS},
        "grid_sample": {
            "input": [2, 3, 5, 7],
            "grid": [2, 4, 6, 2],
            "grid_range": [-1.3, 1.3],
            "modes": [[p, ac] for p, ac in GRID_MODES],
            "loss": "sum(output * weights)",
        },
        "loss": {
            "images": [BATCH, 3, HEIGHT, WIDTH],
            "factors": FACTORS,
            "alpha": ALPHA,
            "weights": {"appearance": W_AP, "smoothness": W_DS, "left_right": W_LR},
            "smoothness": "x and y (the paper's Eq. 3)",
            "warp": "grid_sample(bilinear, zeros, align_corners=True) at x + shift * w",
            "pyramid": "avg_pool2d(r) (resize_area for integer factors)",
            "values": values,
        },
        "monodepth_sampler_vs_grid_sample_max_abs": sampler_err,
        "files_sha256": files,
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    print(json.dumps(values, indent=2))


if __name__ == "__main__":
    main()
