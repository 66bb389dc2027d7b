#!/usr/bin/env python3
"""depthkit stereo against OpenCV's StereoSGBM on the Middlebury 2014 Motorcycle pair.

The pair is the one scikit-image ships (`skimage.data.stereo_motorcycle()`: the Middlebury
2014 Motorcycle images at 1/4 size, 741 x 500, with ground truth; nothing is downloaded). Both
matchers get the same grey images (Pillow's convert("L")) and the same disparity range (the
scene's ndisp 280 / 4 = 70, rounded up to 80 as both need a multiple of 16), and are scored by
the same code: MiddEval3's evaldisp rules (holes count as bad; docs/stereo.md), on every pixel
with ground truth (scikit-image has no occlusion mask).

OpenCV runs with the parameters its documentation recommends (StereoSGBM::create: P1 = 8 * cn
* blockSize^2, P2 = 32 * cn * blockSize^2, uniquenessRatio 10 (5..15), speckleWindowSize 100
(50..200), speckleRange 2 (1 or 2, times 16 internally), disp12MaxDiff 1) for blockSize 3, 5
and 7, in its default mode (MODE_SGBM: 5 directions, one pass) and MODE_HH (8 directions).
The runs are interleaved (OpenCV, depthkit, OpenCV, ...) and the medians printed; depthkit's
time is the matching alone, as the command reports it in time<NAME>.txt (OpenCV's is the
compute() call), and the whole command's wall time is printed too. depthkit runs once per
process, so its buffers are fresh every time; OpenCV's matchers keep theirs between calls, so
two of them are also timed made afresh for each call ("fresh"). depthkit's 5-path mode is the
counterpart of MODE_SGBM (5 directions, one pass), its 8-path mode that of MODE_HH.

    /work/pyref/bin/python scripts/bench/compare_stereo.py [--runs 7] [--threads 2]
        [--depthkit target/release/depthkit] [--keep DIR]

Needs numpy, Pillow, scikit-image and opencv-python-headless (the versions are printed).
"""

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np
import PIL
import skimage
from PIL import Image
from skimage import data

NUM_DISP = 80
F, CX, CY, DOFFS, BASELINE_MM = 994.978, 311.193, 254.877, 31.086, 193.001


def write_pfm(path, disp):
    h, w = disp.shape
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1\n" % (w, h))
        f.write(np.ascontiguousarray(disp[::-1].astype("<f4")).tobytes())


def read_pfm(path):
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        dt = "<f4" if scale < 0 else ">f4"
        return np.frombuffer(f.read(), dt).reshape(h, w)[::-1].astype(np.float32)


def metrics(pred, gt, max_disp):
    """MiddEval3 evaldisp (as scripts/reference/export_stereo_fixtures.py, which the Rust
    metrics are tested against): holes count as bad, valid values clipped to the range."""
    evaluated = np.isfinite(gt)
    n = int(evaluated.sum())
    d, g = pred[evaluated].astype(np.float64), gt[evaluated].astype(np.float64)
    valid = np.isfinite(d)
    invalid = int((~valid).sum())
    err = np.abs(np.clip(d[valid], 0, max_disp) - g[valid])
    out = {f"bad{t:g}": 100.0 * (int((err > t).sum()) + invalid) / n for t in (1.0, 2.0, 4.0)}
    out.update(avg=float(err.mean()), rms=float(np.sqrt((err**2).mean())), invalid=100.0 * invalid / n)
    return out


def scene(dir_):
    left, right, disp = data.stereo_motorcycle()
    os.makedirs(dir_, exist_ok=True)
    grey = [np.asarray(Image.fromarray(im).convert("L")) for im in (left, right)]
    for name, g in zip(("im0.png", "im1.png"), grey):
        Image.fromarray(g).save(os.path.join(dir_, name))
    h, w = disp.shape
    with open(os.path.join(dir_, "calib.txt"), "w") as f:
        f.write(
            f"cam0=[{F} 0 {CX}; 0 {F} {CY}; 0 0 1]\ncam1=[{F} 0 {CX + DOFFS:.3f}; 0 {F} {CY}; 0 0 1]\n"
            f"doffs={DOFFS}\nbaseline={BASELINE_MM}\nwidth={w}\nheight={h}\nndisp=70\n"
        )
    gt = np.where(np.isfinite(disp), disp, np.inf).astype(np.float32)
    write_pfm(os.path.join(dir_, "disp0.pfm"), gt)
    return grey, gt


def opencv_matchers():
    out = {}
    for mode_name, mode in [("SGBM", cv2.STEREO_SGBM_MODE_SGBM), ("HH", cv2.STEREO_SGBM_MODE_HH)]:
        for bs in (3, 5, 7):
            out[f"opencv {mode_name} bs{bs}"] = cv2.StereoSGBM_create(
                minDisparity=0,
                numDisparities=NUM_DISP,
                blockSize=bs,
                P1=8 * 1 * bs * bs,
                P2=32 * 1 * bs * bs,
                disp12MaxDiff=1,
                uniquenessRatio=10,
                speckleWindowSize=100,
                speckleRange=2,
                mode=mode,
            )
    return out


def run_opencv(matcher, grey):
    t0 = time.perf_counter()
    raw = matcher.compute(grey[0], grey[1])
    t = time.perf_counter() - t0
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.inf  # (minDisparity - 1) * 16 marks invalid pixels
    return d, t


def run_depthkit(exe, scene_dir, out_dir, threads, extra):
    cmd = [exe, "stereo", scene_dir, "--out", out_dir, "--overwrite", "--quiet", "--threads", str(threads)]
    t0 = time.perf_counter()
    subprocess.run(cmd + extra, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    with open(os.path.join(out_dir, "timedepthkit.txt")) as f:
        t = float(f.read())
    return read_pfm(os.path.join(out_dir, "disp0depthkit.pfm")), t, wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--depthkit", default=os.path.join("target", "release", "depthkit"))
    ap.add_argument("--keep", help="write the scene and the outputs here (default: a temporary folder)")
    ap.add_argument("--depthkit-args", default="", help="extra flags for depthkit stereo (quoted)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    work = args.keep or tempfile.mkdtemp(prefix="compare_stereo_")
    scene_dir, out_dir = os.path.join(work, "motorcycle"), os.path.join(work, "depthkit")
    grey, gt = scene(scene_dir)
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, pillow {PIL.__version__}, "
          f"scikit-image {skimage.__version__}, opencv {cv2.__version__} ({args.threads} threads)")
    print(f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs; "
          f"pair {gt.shape[1]}x{gt.shape[0]}, {NUM_DISP} disparities, {int(np.isfinite(gt).sum())} pixels with ground truth")
    matchers = opencv_matchers()
    # The same OpenCV matchers made afresh for every call: their buffers are allocated (and
    # the pages faulted in) each time, as in a process that matches one pair.
    cold = {f"{n} (fresh)": n for n in ("opencv SGBM bs3", "opencv HH bs3")}
    variants = {"depthkit 8 paths": ["--paths", "8"], "depthkit 5 paths": ["--paths", "5"]}
    names = list(matchers) + list(cold) + list(variants)
    times = {name: [] for name in names}
    wall = {name: [] for name in variants}
    results = {}
    extra = args.depthkit_args.split()
    fresh = opencv_matchers
    for _ in range(args.runs):
        for name, m in matchers.items():
            results[name], t = run_opencv(m, grey)
            times[name].append(t)
        for name, base in cold.items():
            results[name], t = run_opencv(fresh()[base], grey)
            times[name].append(t)
        for name, flags in variants.items():
            results[name], t, w = run_depthkit(args.depthkit, scene_dir, out_dir, args.threads, flags + extra)
            times[name].append(t)
            wall[name].append(w)
    print(f"\n{'matcher':<26} {'bad-1.0':>8} {'bad-2.0':>8} {'bad-4.0':>8} {'avgerr':>7} {'rms':>7} {'invalid':>8} {'time ms':>8}")
    for name in names:
        m = metrics(results[name], gt, NUM_DISP)
        t = statistics.median(times[name])
        print(f"{name:<26} {m['bad1']:8.2f} {m['bad2']:8.2f} {m['bad4']:8.2f} {m['avg']:7.3f} {m['rms']:7.3f} "
              f"{m['invalid']:8.2f} {1000 * t:8.1f}")
    print("\ntime ratios (OpenCV / depthkit, medians; > 1: depthkit faster):")
    for dk, ocv in [("depthkit 5 paths", "opencv SGBM"), ("depthkit 8 paths", "opencv HH")]:
        for name in names:
            if name.startswith(ocv):
                r = statistics.median(times[name]) / statistics.median(times[dk])
                print(f"  {name:<26} / {dk}: {r:.2f}")
    for name, w in wall.items():
        print(f"{name} whole command (load, match, write every output): median {1000 * statistics.median(w):.0f} ms")
    print(f"medians of {args.runs} interleaved runs; outputs in {work}")


if __name__ == "__main__":
    main()
