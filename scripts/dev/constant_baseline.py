#!/usr/bin/env python3
"""The demo's constant predictor: exp of the training split's mean log-depth target (the
tutorial's clipped target, t = clip(ln(clip(d, 0.1, m)), 0.1, ln m), m = min(300, P99(d)),
over valid pixels, here at full resolution), written as one .npy per held-out image, for
`depthkit eval --pred-dir OUT --pred-kind depth`.

    /work/pyref/bin/python scripts/dev/constant_baseline.py TRAIN_ROOT TEST_ROOT OUT_DIR

TRAIN_ROOT holds train/, TEST_ROOT val/ (as `depthkit synth --split` writes them); needs numpy.
Used for the proof run of docs/self-supervised.md."""
import glob, os, sys
import numpy as np
train, test, out = sys.argv[1:4]
s, n = 0.0, 0
for f in sorted(glob.glob(f"{train}/train/**/*_depth.npy", recursive=True)):
    d = np.load(f).squeeze().astype(np.float32)
    v = np.load(f.replace("_depth.npy", "_depth_mask.npy")) > 0
    m = min(300.0, float(np.percentile(d, 99)))
    t = np.minimum(np.maximum(np.log(np.minimum(np.maximum(d, 0.1), m)), 0.1), np.log(m))
    s += float(t[v].sum()); n += int(v.sum())
c = float(np.exp(s / n))
print(f"mean log depth {s/n:.6f} -> constant {c:.4f} m over {n} pixels")
os.makedirs(out, exist_ok=True)
for f in sorted(glob.glob(f"{test}/val/**/*.png", recursive=True)):
    if f.endswith("_depth.png"):
        continue
    d = np.load(f.replace(".png", "_depth.npy")).squeeze()
    np.save(os.path.join(out, os.path.basename(f)[:-4] + ".npy"), np.full(d.shape, c, np.float32))
