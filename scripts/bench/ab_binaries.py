#!/usr/bin/env python3
"""Interleaved A/B of whole depthkit binaries on the workloads a change must not slow down.

    python scripts/bench/ab_binaries.py --model DIR [--rounds 3] [--threads 2] \\
        [--workloads forward,resnet50/1/256/2,resnet18/4/128/32] \\
        NAME=PATH[:ENV=VALUE:...] NAME=PATH ...

``forward`` is ``depthkit bench --model DIR`` (the Depth Anything forward at 518×686, f32);
``ENCODER/WIDTH_SCALE/IMG_SIZE/BATCH`` is ``depthkit bench --train-step`` (one U-Net training
step). Each round runs every workload on every binary once, the binaries' order rotating from
round to round so that drift of the machine falls on all of them; each run is the median of
``--runs`` timed calls after ``--warmup``. A binary may carry its own environment
(``head-old-blocking=target/release/depthkit:DEPTHKIT_GEMM_BLOCKING=256,224,2048,fixed``).
The table gives, per workload and binary, the median over the rounds of the per-run medians,
their spread (min–max), and the ratio to the first binary: the median of the per-round ratios
(each against the first binary's time in the same round, so that slow drift cancels; below
1 = faster).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys


def run_json(cmd, env):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    line = [l for l in out.splitlines() if l.strip().startswith("{")][-1]
    return json.loads(line)


def command(path, workload, args):
    common = ["--device", "cpu", "--threads", str(args.threads), "--json"]
    if workload == "forward":
        return [path, "bench", "--model", args.model, "--runs", str(args.runs),
                "--warmup", str(args.warmup)] + common
    enc, ws, size, batch = workload.split("/")
    return [path, "bench", "--train-step", "--encoder", enc, "--width-scale", ws,
            "--img-size", size, "--batch", batch, "--runs", str(args.train_runs),
            "--warmup", "1"] + common


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a Depth Anything folder (e.g. a random V2-Small)")
    ap.add_argument("--workloads", default="forward,resnet50/1/256/2,resnet18/4/128/32")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=5, help="timed forwards per run")
    ap.add_argument("--train-runs", type=int, default=3, help="timed training steps per run")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("binaries", nargs="+", help="NAME=PATH[:ENV=VALUE:...]")
    args = ap.parse_args()
    bins = []
    for spec in args.binaries:
        name, rest = spec.split("=", 1)
        path, *envs = rest.split(":")
        bins.append((name, path, dict(e.split("=", 1) for e in envs if e)))
    workloads = args.workloads.split(",")
    results = {(w, name): [] for w in workloads for name, _, _ in bins}
    for r in range(args.rounds):
        order = bins[r % len(bins):] + bins[: r % len(bins)]
        for w in workloads:
            for name, path, extra in order:
                env = dict(os.environ, **extra)
                ms = run_json(command(path, w, args), env)["median_ms"]
                results[(w, name)].append(ms)
                print(f"round {r + 1} {w} {name}: {ms:.1f} ms", file=sys.stderr, flush=True)
    print(f"| workload ({args.threads} threads) | binary | median ms | spread ms | per-round ratios | ratio |")
    print("|---|---|---|---|---|---|")
    for w in workloads:
        base = results[(w, bins[0][0])]
        for name, _, _ in bins:
            xs = results[(w, name)]
            ratios = [x / b for x, b in zip(xs, base)]
            shown = " ".join(f"{r:.2f}" for r in ratios)
            print(f"| {w} | {name} | {statistics.median(xs):.1f} | {min(xs):.0f}–{max(xs):.0f} "
                  f"| {shown} | {statistics.median(ratios):.3f} |")


if __name__ == "__main__":
    main()
