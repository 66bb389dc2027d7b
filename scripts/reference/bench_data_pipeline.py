#!/usr/bin/env python3
"""Time the Keras tutorial's `load_and_preprocess_data` on DIODE-format files (per core).

The function below is the tutorial's (Keras example "Monocular depth estimation", DataGenerator
.load), unchanged apart from taking paths: cv2.imread, BGR->RGB, cv2.resize to 256x256, /255;
depth squeeze, mask > 0, max_depth = min(300, P99), clip, log where mask, masked_where, clip,
cv2.resize, expand_dims. cv2 runs single-threaded so that the number is per core.

Usage: /work/pyref/bin/python scripts/reference/bench_data_pipeline.py DIODE_DIR [MAX_SAMPLES]
"""

import glob
import os
import platform
import sys
import time

import cv2
import numpy as np

DIM = (256, 256)


def load(image_path, depth_map, mask):
    """The tutorial's DataGenerator.load, verbatim in substance."""
    image_ = cv2.imread(image_path)
    image_ = cv2.cvtColor(image_, cv2.COLOR_BGR2RGB)
    image_ = cv2.resize(image_, DIM)
    image_ = tf_image_convert(image_)

    depth_map = np.load(depth_map).squeeze()

    mask = np.load(mask)
    mask = mask > 0

    max_depth = min(300, np.percentile(depth_map, 99))
    depth_map = np.clip(depth_map, 0.1, max_depth)
    depth_map = np.log(depth_map, where=mask)

    depth_map = np.ma.masked_where(~mask, depth_map)

    depth_map = np.clip(depth_map, 0.1, np.log(max_depth))
    depth_map = cv2.resize(depth_map, DIM)
    depth_map = np.expand_dims(depth_map, axis=2)
    depth_map = depth_map.astype(np.float32)
    return image_, depth_map


def tf_image_convert(img):
    # tf.image.convert_image_dtype(uint8 -> float32) is a division by 255.
    return img.astype(np.float32) / 255.0


def main():
    root = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 64
    cv2.setNumThreads(1)
    images = sorted(glob.glob(os.path.join(root, "**", "*.png"), recursive=True))[:n]
    triples = [(p, p[:-4] + "_depth.npy", p[:-4] + "_depth_mask.npy") for p in images]
    for t in triples:  # warm the page cache
        for p in t:
            with open(p, "rb") as f:
                f.read()
    best = float("inf")
    for _ in range(2):
        start = time.perf_counter()
        for t in triples:
            load(*t)
        best = min(best, time.perf_counter() - start)
    h, w = cv2.imread(images[0]).shape[:2]
    print(f"python {platform.python_version()} numpy {np.__version__} opencv {cv2.__version__}")
    print(f"source {w}x{h} -> {DIM[0]}x{DIM[1]}, {len(triples)} samples, 1 thread")
    print(f"tutorial load: {best:.3f} s, {len(triples) / best:.1f} samples/s per core")


if __name__ == "__main__":
    main()
