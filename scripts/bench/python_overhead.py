#!/usr/bin/env python3
"""The depthkit Python package against `depthkit predict` and the transformers pipeline.

    python scripts/bench/python_overhead.py --model DIR --image photo.jpg \\
        --depthkit target/release/depthkit [--threads 2] [--n 3] [--rounds 3] [--transformers]

Per round, interleaved, each engine does the same `--n` images (one photo under different
names) and the median time per image is reported:
- cli: `depthkit predict --threads T` on the N files (its own "ms per image" line: decode,
  forward, resize, writing .npy and .png; the model load is not counted);
- python: `DepthAnything.predict(path)` then `DepthOutput.save(base)` in this process (the same
  work; the model is loaded once, before the rounds);
- transformers (with --transformers, in an environment that has torch and transformers):
  `pipeline("depth-estimation")` on the same folder model, `torch.set_num_threads(T)`, the
  pipeline call only (no files written).
Prints a table of medians and the ratios to the CLI; `--json FILE` keeps every round.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def cli_round(exe: str, model: str, images: list, out: Path, threads: int) -> float:
    shutil.rmtree(out, ignore_errors=True)
    r = subprocess.run(
        [exe, "predict", "--model", model, "--threads", str(threads), "--quiet", "--out",
         str(out), *map(str, images)],
        capture_output=True, text=True, check=True,
    )
    m = re.search(r"\(([\d.]+) ms per image", r.stderr)
    if not m:
        raise SystemExit(f"cannot read the CLI's time from: {r.stderr}")
    return float(m.group(1)) / 1000.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a local Depth Anything folder")
    ap.add_argument("--image", required=True, type=Path)
    ap.add_argument("--depthkit", required=True, help="the depthkit binary (release build)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n", type=int, default=3, help="images per engine per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--transformers", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import depthkit

    tmp = Path(tempfile.mkdtemp(prefix="dk-bench-"))
    images = []
    for i in range(args.n):
        p = tmp / "in" / f"img{i}{args.image.suffix}"
        p.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(args.image, p)
        images.append(p)
    model = depthkit.DepthAnything.from_pretrained(args.model, threads=args.threads)
    pipe = None
    if args.transformers:
        import torch
        from transformers import pipeline

        torch.set_num_threads(args.threads)
        pipe = pipeline("depth-estimation", model=args.model, device="cpu")

    def python_round() -> float:
        out = tmp / "py"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        start = time.perf_counter()
        for p in images:
            model.predict(p).save(out / p.stem)
        return (time.perf_counter() - start) / len(images)

    def transformers_round() -> float:
        from PIL import Image

        start = time.perf_counter()
        for p in images:
            pipe(Image.open(p))
        return (time.perf_counter() - start) / len(images)

    engines = {
        "cli": lambda: cli_round(args.depthkit, args.model, images, tmp / "cli", args.threads),
        "python": python_round,
    }
    if pipe is not None:
        engines["transformers"] = transformers_round
    rounds = {k: [] for k in engines}
    for r in range(args.rounds):
        for name, run in engines.items():
            rounds[name].append(run())
            print(f"round {r + 1} {name}: {rounds[name][-1] * 1000:.0f} ms/image", file=sys.stderr)
    shutil.rmtree(tmp, ignore_errors=True)

    base = statistics.median(rounds["cli"])
    print(f"| engine | ms per image (median of {args.rounds}) | / cli |")
    print("|---|---|---|")
    for name, times in rounds.items():
        med = statistics.median(times)
        print(f"| {name} | {med * 1000:.0f} | {med / base:.3f} |")
    if args.json:
        args.json.write_text(json.dumps({"threads": args.threads, "n": args.n, "rounds": rounds}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
