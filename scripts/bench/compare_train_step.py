#!/usr/bin/env python3
"""Time one U-Net training step, or one Depth Anything fine-tuning step, in depthkit and in
PyTorch, interleaved, in one run.

    python scripts/bench/compare_train_step.py [--configs resnet50/1/256/2,resnet18/4/128/32]
        [--runs 3] [--warmup 1] [--threads 2] [--rounds 2] [--depthkit PATH]
    python scripts/bench/compare_train_step.py --finetune MODEL_DIR [--configs 518/2] ...

Each config is ENCODER/WIDTH_SCALE/IMG_SIZE/BATCH, or with ``--finetune`` IMG_SIZE/BATCH (the
metric step of ``depthkit bench --finetune-step`` against ``bench_finetune_torch.py``). Each round runs, per config,
``depthkit bench --train-step --json`` (release build: target/release/depthkit) and
``scripts/reference/bench_train_torch.py --json`` once each, alternating which goes first.
The table reports the median of the per-round medians (whole step and each phase), the ratio
depthkit / PyTorch (below 1 = depthkit faster) and each side's peak resident memory (the
largest over the rounds).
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
    ap.add_argument("--configs", default=None)
    ap.add_argument("--finetune", metavar="MODEL_DIR", default=None)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--depthkit", default=os.path.join(ROOT, "target/release/depthkit"))
    ap.add_argument("--python", default=sys.executable)
    args = ap.parse_args()

    if args.configs is None:
        args.configs = "518/2" if args.finetune else "resnet50/1/256/2,resnet18/4/128/32"
    configs = []
    for c in args.configs.split(","):
        if args.finetune:
            size, batch = c.split("/")
            configs.append(("depth-anything", 0, int(size), int(batch)))
        else:
            enc, ws, size, batch = c.split("/")
            configs.append((enc, int(ws), int(size), int(batch)))
    keys = ["median_ms", "forward_ms", "backward_ms", "adam_ms"]
    results = {c: {"depthkit": [], "pytorch": []} for c in configs}
    common = ["--runs", str(args.runs), "--warmup", str(args.warmup), "--threads", str(args.threads), "--json"]
    for r in range(args.rounds):
        for cfg in configs:
            enc, ws, size, batch = cfg
            if args.finetune:
                flags = ["--model", args.finetune, "--img-size", str(size), "--batch", str(batch)]
                dk_cmd = [args.depthkit, "bench", "--finetune-step", "--device", "cpu"] + flags + common
                pt_cmd = [args.python, os.path.join(ROOT, "scripts/reference/bench_finetune_torch.py")] + flags + common
            else:
                flags = ["--encoder", enc, "--width-scale", str(ws), "--img-size", str(size), "--batch", str(batch)]
                dk_cmd = [args.depthkit, "bench", "--train-step", "--device", "cpu"] + flags + common
                pt_cmd = [args.python, os.path.join(ROOT, "scripts/reference/bench_train_torch.py")] + flags + common
            order = [("depthkit", dk_cmd), ("pytorch", pt_cmd)]
            if r % 2:
                order.reverse()
            for side, cmd in order:
                results[cfg][side].append(run_json(cmd))
    print("| workload | side | step ms | forward ms | backward ms | Adam ms | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|")
    summary = []
    for cfg, r in results.items():
        enc, ws, size, batch = cfg
        if args.finetune:
            name = f"fine-tuning {os.path.basename(args.finetune.rstrip('/'))} {size}² batch {batch} ({args.threads} threads)"
        else:
            name = f"{enc} /{ws} {size}² batch {batch} ({args.threads} threads)"
        med = {}
        for side in ("depthkit", "pytorch"):
            med[side] = {k: statistics.median(x[k] for x in r[side]) for k in keys}
            peak = max((x["peak_rss_mib"] or 0) for x in r[side])
            m = med[side]
            print(f"| {name} | {side} | {m['median_ms']:.0f} | {m['forward_ms']:.0f} | {m['backward_ms']:.0f} "
                  f"| {m['adam_ms']:.0f} | {peak:.0f} |")
        summary.append((name, med["depthkit"]["median_ms"] / med["pytorch"]["median_ms"]))
    print()
    print("| workload | ratio depthkit / PyTorch (step) |")
    print("|---|---|")
    for name, ratio in summary:
        print(f"| {name} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
