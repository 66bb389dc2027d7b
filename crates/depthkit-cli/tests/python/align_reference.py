"""depthkit's robust scale-and-shift fit in disparity, written again in numpy from its
documentation (crates/depthkit/src/geometry/align.rs, docs/point-clouds.md), for the CLI test.

Usage: align_reference.py PREDICTION.npy METRIC_MAP.npy relative|metric
Prints {"scale", "shift", "known", "inliers", "iterations", "converged"} as JSON.
"""

import json
import sys

import numpy as np

MIN_KNOWN = 3
MAX_ITERATIONS = 20


def fit(pred: np.ndarray, target: np.ndarray, kind: str) -> dict:
    pred = pred.astype(np.float64).ravel()
    target = target.astype(np.float64).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        x = pred if kind == "relative" else np.where(pred > 0, 1.0 / pred, np.nan)
        known = np.isfinite(x) & np.isfinite(target) & (target > 0)
        x, y = x[known], 1.0 / target[known]

    def lstsq(mask: np.ndarray) -> tuple[float, float]:
        a = np.stack([x[mask], np.ones(mask.sum())], axis=1)
        (s, t), *_ = np.linalg.lstsq(a, y[mask], rcond=None)
        return float(s), float(t)

    inliers = np.ones(x.size, dtype=bool)
    s, t = lstsq(inliers)
    iterations, converged = 0, False
    while True:
        e = np.abs(s * x + t - y) / y
        threshold = max(3.0 * 1.4826 * float(np.median(e)), 1e-6)
        new = e <= threshold
        if np.array_equal(new, inliers):
            converged = True
            break
        if iterations == MAX_ITERATIONS or new.sum() < MIN_KNOWN:
            break
        s, t = lstsq(new)
        inliers = new
        iterations += 1
    return {
        "scale": s,
        "shift": t,
        "known": int(known.sum()),
        "inliers": int(inliers.sum()),
        "iterations": iterations,
        "converged": converged,
    }


if __name__ == "__main__":
    print(json.dumps(fit(np.load(sys.argv[1]), np.load(sys.argv[2]), sys.argv[3])))
