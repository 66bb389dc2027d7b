#!/usr/bin/env python3
"""Export golden fixtures for depthkit's evaluation core (`crates/depthkit/src/eval`).

This is an *independent* numpy implementation of the protocol documented in
`docs/evaluation.md`: the valid-pixel rule, prediction sanitising, the nine metrics, the four
alignments (none, median, lsq-depth, lsq-disparity), bilinear resizing, per-image / pixel-pooled
accumulation, and the per-domain aggregation of `evaluate`. It is written vectorised (numpy
`lstsq`, `median`, boolean indexing), while the Rust code works pixel by pixel with running f64
sums, so the two share formulas but no code.

Run from the repository root:

    /work/pyref/bin/python scripts/reference/export_eval_fixtures.py

It writes `crates/depthkit/tests/fixtures/eval/`: `cases.json`, `evaluate.json`, `manifest.json`
and small `.npy` inputs and aligned outputs. The output is deterministic (fixed seeds below, no
timestamps); `manifest.json` records the numpy / torch / Python versions, the seeds and each
file's size. torch (when installed) is only used to cross-check the numpy bilinear resize against
`F.interpolate(mode="bilinear", align_corners=False)`; the check's maximum error is recorded.
"""

import json
import os
import platform
import sys

import numpy as np

OUT = os.path.join("crates", "depthkit", "tests", "fixtures", "eval")
SEED_CASES = 20240611
SEED_EVALUATE = 7
SILOG_LAMBDA = 0.5
DIODE_RANGE = (0.6, 350.0)
ALIGNMENTS = ["none", "median", "lsq-depth", "lsq-disparity"]
# A fit whose input variance is at most this fraction of its mean square counts as degenerate.
DEGENERATE_VAR = 1e-12
F32 = np.float32
F64 = np.float64


# --------------------------------------------------------------------------------------------
# The reference protocol
# --------------------------------------------------------------------------------------------


def valid_pixels(gt, mask, lo, hi):
    """mask > 0, gt finite, lo <= gt <= hi (comparisons in float32, as in Rust)."""
    gt = gt.astype(F32)
    with np.errstate(invalid="ignore"):
        return (mask > 0) & np.isfinite(gt) & (gt >= F32(lo)) & (gt <= F32(hi))


def sanitize(depth, lo, hi):
    """NaN -> lo, then clamp to [lo, hi] (+inf -> hi, -inf and <= 0 -> lo)."""
    d = np.asarray(depth, dtype=F32)
    d = np.where(np.isnan(d), F32(lo), d)
    return np.clip(d, F32(lo), F32(hi)).astype(F32)


def metrics(pred, gt, mask, lo, hi):
    """The nine metrics on the valid pixels, or None when no pixel is valid."""
    v = valid_pixels(gt, mask, lo, hi)
    if not v.any():
        return None, 0
    p = sanitize(pred, lo, hi)[v].astype(F64)
    g = gt.astype(F32)[v].astype(F64)
    return metrics_from_values(p, g), int(v.sum())


def metrics_from_values(p, g):
    ratio = np.maximum(g / p, p / g)
    diff = p - g
    dlog = np.log(p) - np.log(g)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean(dlog**2))),
        "log10": float(np.mean(np.abs(np.log10(p) - np.log10(g)))),
        "silog": float(np.sqrt(max(np.mean(dlog**2) - SILOG_LAMBDA * np.mean(dlog) ** 2, 0.0))),
        "d1": float(np.mean(ratio < 1.25)),
        "d2": float(np.mean(ratio < 1.25**2)),
        "d3": float(np.mean(ratio < 1.25**3)),
    }


def reciprocal(v):
    """1/v for v > 0, +inf for v <= 0, NaN stays NaN (in float64)."""
    v = np.asarray(v, dtype=F64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(v > 0, 1.0 / np.where(v > 0, v, 1.0), np.inf)
    out[np.isnan(v)] = np.nan
    return out


def space_of(alignment):
    return "disparity" if alignment == "lsq-disparity" else "depth"


def align(pred, gt, mask, alignment, kind, lo, hi):
    """Returns (aligned float32 depth, scale, shift)."""
    space = space_of(alignment)
    x = pred.astype(F64)
    if kind != space:
        x = reciprocal(x)
    fit = valid_pixels(gt, mask, lo, hi) & np.isfinite(x)
    g = gt.astype(F32).astype(F64)
    s, t = 1.0, 0.0
    if alignment == "median":
        if fit.any():
            mp = float(np.median(x[fit]))
            mg = float(np.median(g[fit]))
            cand = mg / mp if mp > 0 else np.nan
            if np.isfinite(cand) and cand > 0:
                s = cand
    elif alignment in ("lsq-depth", "lsq-disparity"):
        if fit.any():
            xs = x[fit]
            ys = g[fit] if space == "depth" else 1.0 / g[fit]
            var = np.mean((xs - xs.mean()) ** 2)
            if var <= DEGENERATE_VAR * np.mean(xs**2):
                s, t = 0.0, float(ys.mean())
            else:
                a = np.stack([xs, np.ones_like(xs)], axis=1)
                (s, t), *_ = np.linalg.lstsq(a, ys, rcond=None)
                s, t = float(s), float(t)
                if not (np.isfinite(s) and np.isfinite(t)):
                    s, t = 0.0, float(ys.mean())
    with np.errstate(invalid="ignore", over="ignore"):
        y = np.full_like(x, t) if s == 0.0 else s * x + t
    if space == "disparity":
        y = reciprocal(y)
    y = np.where(np.isnan(y), lo, np.clip(y, F64(F32(lo)), F64(F32(hi))))
    return y.astype(F32), s, t


def resize_bilinear(src, out_h, out_w):
    """Bilinear, half-pixel centres (align_corners=False), no antialias, float64 weights."""
    in_h, in_w = src.shape

    def taps(n_in, n_out):
        pos = (np.arange(n_out, dtype=F64) + 0.5) * (n_in / n_out) - 0.5
        pos = np.maximum(pos, 0.0)
        i0 = np.minimum(np.floor(pos).astype(np.int64), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, pos - i0

    y0, y1, ly = taps(in_h, out_h)
    x0, x1, lx = taps(in_w, out_w)
    s = src.astype(F64)
    top = s[y0][:, x0] * (1 - lx) + s[y0][:, x1] * lx
    bot = s[y1][:, x0] * (1 - lx) + s[y1][:, x1] * lx
    return (top * (1 - ly)[:, None] + bot * ly[:, None]).astype(F32)


def accumulate(items):
    """items: list of (aligned pred, gt, mask, lo, hi). Mean over images, pooled over pixels."""
    per_image, ps, gs = [], [], []
    for p, g, m, lo, hi in items:
        met, n = metrics(p, g, m, lo, hi)
        if met is None:
            continue
        per_image.append(met)
        v = valid_pixels(g, m, lo, hi)
        ps.append(sanitize(p, lo, hi)[v].astype(F64))
        gs.append(g.astype(F32)[v].astype(F64))
    if not per_image:
        return None
    mean = {k: float(np.mean([m[k] for m in per_image])) for k in per_image[0]}
    pooled = metrics_from_values(np.concatenate(ps), np.concatenate(gs))
    return {
        "n_images": len(per_image),
        "n_pixels": int(sum(len(p) for p in ps)),
        "mean": mean,
        "pooled": pooled,
    }


# --------------------------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------------------------

written = {}


def save_npy(name, arr):
    path = os.path.join(OUT, name)
    np.save(path, np.ascontiguousarray(arr.astype(F32)))
    written[name] = os.path.getsize(path)
    return name


def diode_like_gt(rng, h, w):
    """Log-uniform depth over [0.3, 420] m (so some pixels fall outside DIODE's range), plus the
    range edges exactly, zeros (DIODE's 'no return'), and a NaN."""
    gt = np.exp(rng.uniform(np.log(0.3), np.log(420.0), size=(h, w))).astype(F32)
    gt[0, 0] = F32(0.6)
    gt[0, 1] = F32(350.0)
    gt[1, :3] = 0.0
    gt[2, 2] = np.nan
    mask = (rng.uniform(size=(h, w)) < 0.85).astype(F32)
    mask[0, :2] = 1.0  # the exact range edges are valid
    mask[1, 0] = 1.0  # a zero depth marked valid: excluded by the range
    mask[2, 2] = 1.0  # a NaN marked valid: excluded by finiteness
    return gt, mask


def make_cases(rng):
    h, w = 16, 20
    cases = []

    gt, mask = diode_like_gt(rng, h, w)
    pred = (gt * np.exp(rng.normal(0.0, 0.2, size=(h, w)))).astype(F32)
    pred[3, 3], pred[3, 4], pred[3, 5], pred[3, 6], pred[3, 7] = 0.0, -1.0, np.nan, np.inf, 1e6
    cases.append(dict(name="metric", kind="depth", range=DIODE_RANGE, gt=gt, mask=mask, pred=pred))
    cases.append(
        dict(name="metric_capped", kind="depth", range=(1.0, 80.0), gt=gt, mask=mask, pred=pred)
    )

    gt, mask = diode_like_gt(rng, h, w)
    with np.errstate(divide="ignore"):
        disp = (3.7 / gt + 0.05 + rng.normal(0.0, 0.02, size=(h, w))).astype(F32)
    disp[~np.isfinite(disp)] = 0.0
    disp[4, 4], disp[4, 5] = 0.0, -0.3
    cases.append(
        dict(name="rel_disparity", kind="disparity", range=DIODE_RANGE, gt=gt, mask=mask, pred=disp)
    )

    gt, mask = diode_like_gt(rng, h, w)
    rel = (0.02 * np.nan_to_num(gt) + 1.5 + rng.normal(0.0, 0.1, size=(h, w))).astype(F32)
    cases.append(dict(name="rel_depth", kind="depth", range=DIODE_RANGE, gt=gt, mask=mask, pred=rel))

    gt, mask = diode_like_gt(rng, h, w)
    const = np.full((h, w), 2.5, dtype=F32)
    cases.append(dict(name="constant", kind="depth", range=DIODE_RANGE, gt=gt, mask=mask, pred=const))
    cases.append(
        dict(name="constant_disparity", kind="disparity", range=DIODE_RANGE, gt=gt, mask=mask,
             pred=const)
    )

    gt, _ = diode_like_gt(rng, h, w)
    gt[7, 9] = F32(4.25)
    one = np.zeros((h, w), dtype=F32)
    one[7, 9] = 1.0
    pred = (np.nan_to_num(gt) * 1.3 + 0.2).astype(F32)
    cases.append(dict(name="single_pixel", kind="depth", range=DIODE_RANGE, gt=gt, mask=one, pred=pred))

    gt, _ = diode_like_gt(rng, h, w)
    none = np.zeros((h, w), dtype=F32)
    cases.append(
        dict(name="no_valid", kind="disparity", range=DIODE_RANGE, gt=gt, mask=none,
             pred=rng.uniform(0.1, 2.0, size=(h, w)).astype(F32))
    )
    return cases


def export_cases(rng):
    cases = make_cases(rng)
    out_cases = []
    aligned_by_case = {}
    for c in cases:
        lo, hi = c["range"]
        name = c["name"]
        entry = {
            "name": name,
            "shape": list(c["gt"].shape),
            "kind": c["kind"],
            "range": {"min": lo, "max": hi},
            "gt": save_npy(f"{name}_gt.npy", c["gt"]) if name != "metric_capped" else "metric_gt.npy",
            "mask": save_npy(f"{name}_mask.npy", c["mask"]) if name != "metric_capped" else "metric_mask.npy",
            "pred": save_npy(f"{name}_pred.npy", c["pred"]) if name != "metric_capped" else "metric_pred.npy",
            "raw_metrics": metrics(c["pred"], c["gt"], c["mask"], lo, hi)[0],
            "n_valid": int(valid_pixels(c["gt"], c["mask"], lo, hi).sum()),
            "alignments": {},
        }
        stack = []
        for a in ALIGNMENTS:
            depth, s, t = align(c["pred"], c["gt"], c["mask"], a, c["kind"], lo, hi)
            met, _ = metrics(depth, c["gt"], c["mask"], lo, hi)
            entry["alignments"][a] = {"scale": s, "shift": t, "metrics": met}
            stack.append(depth)
            aligned_by_case[(name, a)] = depth
        entry["aligned"] = save_npy(f"{name}_aligned.npy", np.stack(stack))
        entry["aligned_order"] = ALIGNMENTS
        out_cases.append(entry)

    # Accumulation over a mix of images (different alignments, ranges; one without valid pixels).
    acc_entries = [
        ("metric", "none"),
        ("metric_capped", "none"),
        ("rel_disparity", "lsq-disparity"),
        ("rel_depth", "lsq-depth"),
        ("single_pixel", "median"),
        ("no_valid", "none"),
    ]
    by_name = {c["name"]: c for c in cases}
    items = []
    for name, a in acc_entries:
        c = by_name[name]
        items.append((aligned_by_case[(name, a)], c["gt"], c["mask"], *c["range"]))
    accumulator = {
        "entries": [{"case": n, "alignment": a} for n, a in acc_entries],
        "expected": accumulate(items),
    }

    # Bilinear resize, checked against torch where available.
    resize = []
    torch_err = None
    for (ih, iw, oh, ow) in [(5, 7, 9, 4), (4, 4, 8, 8), (6, 3, 6, 3), (3, 8, 1, 5), (16, 20, 7, 13)]:
        src = rng.normal(size=(ih, iw)).astype(F32)
        dst = resize_bilinear(src, oh, ow)
        resize.append({
            "in": [ih, iw], "out": [oh, ow],
            "src": [float(v) for v in src.ravel()],
            "expected": [float(v) for v in dst.ravel()],
        })
        try:
            import torch
            import torch.nn.functional as F

            ref = F.interpolate(torch.from_numpy(src)[None, None], size=(oh, ow), mode="bilinear",
                                align_corners=False).numpy()[0, 0]
            err = float(np.max(np.abs(ref - dst)))
            torch_err = err if torch_err is None else max(torch_err, err)
        except ImportError:
            pass
    if torch_err is not None:
        assert torch_err < 1e-5, f"numpy bilinear disagrees with torch: {torch_err}"

    doc = {
        "silog_lambda": SILOG_LAMBDA,
        "degenerate_var": DEGENERATE_VAR,
        "cases": out_cases,
        "accumulator": accumulator,
        "resize": resize,
    }
    return doc, torch_err


def export_evaluate(rng):
    """An end-to-end `evaluate` run: 5 images over two domains, disparity predictions at various
    sizes (resized to the ground truth), alignment auto -> lsq-disparity, one image skipped."""
    lo, hi = DIODE_RANGE
    specs = [
        ("00019_00183_indoors_000_010", "indoors", (12, 16), (6, 8)),
        ("00019_00183_indoors_010_020", "indoors", (12, 16), (12, 16)),
        ("00022_00192_outdoor_000_000", "outdoor", (12, 16), (24, 32)),
        ("00022_00193_outdoor_000_010", "outdoor", (12, 16), (9, 11)),
        ("00022_00194_outdoor_000_020", "outdoor", (12, 16), (12, 16)),
    ]
    samples, rows, skipped = [], [], []
    by_domain = {}
    for i, (stem, domain, (h, w), (ph, pw)) in enumerate(specs):
        gt, mask = diode_like_gt(rng, h, w)
        if i == 4:
            mask[:] = 0.0  # no valid pixel: skipped, listed in the report
        small = resize_bilinear(np.nan_to_num(gt, nan=1.0), ph, pw)
        pred = (2.0 / np.maximum(small, 0.3) + 0.1 + rng.normal(0.0, 0.01, size=(ph, pw))).astype(F32)
        samples.append({
            "stem": stem, "domain": domain, "height": h, "width": w,
            "pred_height": ph, "pred_width": pw,
            "gt": save_npy(f"eval_{i}_gt.npy", gt),
            "mask": save_npy(f"eval_{i}_mask.npy", mask),
            "pred": save_npy(f"eval_{i}_pred.npy", pred),
        })
        full = pred if (ph, pw) == (h, w) else resize_bilinear(pred, h, w)
        depth, s, t = align(full, gt, mask, "lsq-disparity", "disparity", lo, hi)
        met, n = metrics(depth, gt, mask, lo, hi)
        if met is None:
            skipped.append(stem)
            continue
        rows.append({"stem": stem, "domain": domain, "scale": s, "shift": t, "n_pixels": n,
                     "metrics": met})
        by_domain.setdefault(domain, []).append((depth, gt, mask, lo, hi))
    all_items = [it for d in by_domain.values() for it in d]
    return {
        "range": {"min": lo, "max": hi},
        "requested_alignment": "auto",
        "pred_kind": "disparity",
        "metric_model": False,
        "alignment": "lsq-disparity",
        "samples": samples,
        "images": rows,
        "skipped": skipped,
        "overall": accumulate(all_items),
        "per_domain": {d: accumulate(items) for d, items in sorted(by_domain.items())},
    }


def main():
    os.makedirs(OUT, exist_ok=True)
    for f in os.listdir(OUT):
        if f.endswith(".npy") or f.endswith(".json"):
            os.remove(os.path.join(OUT, f))
    rng = np.random.default_rng(SEED_CASES)
    cases, torch_err = export_cases(rng)
    evaluate = export_evaluate(np.random.default_rng(SEED_EVALUATE))
    for name, doc in [("cases.json", cases), ("evaluate.json", evaluate)]:
        path = os.path.join(OUT, name)
        with open(path, "w") as f:
            json.dump(doc, f, indent=1, allow_nan=False)
            f.write("\n")
        written[name] = os.path.getsize(path)
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:
        torch_version = None
    manifest = {
        "script": "scripts/reference/export_eval_fixtures.py",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch_for_resize_check": torch_version,
        "resize_max_abs_diff_vs_torch": torch_err,
        "seeds": {"cases": SEED_CASES, "evaluate": SEED_EVALUATE},
        "silog": {"lambda": SILOG_LAMBDA, "times_100": False},
        "files": dict(sorted(written.items())),
        "total_bytes": int(sum(written.values())),
    }
    with open(os.path.join(OUT, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")
    print(f"wrote {len(written) + 1} files, {manifest['total_bytes']} bytes, to {OUT}",
          file=sys.stderr)


if __name__ == "__main__":
    main()
