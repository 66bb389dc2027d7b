#!/usr/bin/env python3
"""Time depthkit against transformers on the same Depth Anything V2 model, interleaved, in one run.

    python scripts/bench/compare_depth_anything.py --model DIR [--sizes 518x686,518x518]
        [--runs 10] [--threads 2] [--rounds 2] [--image FILE] [--dtypes fp32,bf16]

DIR is a model directory both sides can load (e.g. one written by
``scripts/reference/bench_torch.py --make-random-model small --out DIR``). Each round runs
``depthkit bench --json`` (release build: target/release/depthkit) and
``scripts/reference/bench_torch.py --json`` once per size; the table reports the median of the
per-round medians and the ratio depthkit / PyTorch (below 1 = depthkit faster).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    line = [l for l in out.splitlines() if l.strip().startswith("{")][-1]
    return json.loads(line)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--sizes", default="518x686")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--image", help="also time the whole predict path on this image")
    ap.add_argument("--depthkit", default=os.path.join(ROOT, "target/release/depthkit"))
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--dtypes", default="fp32",
                    help="comma-separated: fp32 and/or bf16 (depthkit --dtype bf16 vs PyTorch CPU autocast)")
    args = ap.parse_args()

    dtypes = args.dtypes.split(",")
    cases = [("forward", s, d) for d in dtypes for s in args.sizes.split(",")]
    if args.image:
        cases += [("predict", args.image, d) for d in dtypes]
    results = {c: {"depthkit": [], "pytorch": []} for c in cases}
    common = ["--runs", str(args.runs), "--warmup", str(args.warmup), "--threads", str(args.threads), "--json"]
    for _ in range(args.rounds):
        for kind, what, dtype in cases:
            extra = ["--size", what] if kind == "forward" else ["--image", what]
            dk_dtype = "f32" if dtype == "fp32" else "bf16"
            dk = run_json([args.depthkit, "bench", "--model", args.model, "--device", "cpu", "--dtype", dk_dtype]
                          + extra + common)
            pt = run_json([args.python, os.path.join(ROOT, "scripts/reference/bench_torch.py"), "--model", args.model,
                           "--dtype", dtype] + extra + common)
            results[(kind, what, dtype)]["depthkit"].append(dk["median_ms"])
            results[(kind, what, dtype)]["pytorch"].append(pt["median_ms"])
    print(f"| workload | dtype | depthkit median ms | PyTorch median ms | ratio |")
    print(f"|---|---|---|---|---|")
    for (kind, what, dtype), r in results.items():
        dk = statistics.median(r["depthkit"])
        pt = statistics.median(r["pytorch"])
        label = "fp32" if dtype == "fp32" else "bf16 (PyTorch: autocast)"
        print(f"| {kind} {what} ({args.threads} threads) | {label} | {dk:.1f} | {pt:.1f} | {dk / pt:.2f} |")


if __name__ == "__main__":
    main()
