#!/usr/bin/env python3
"""Time one metric fine-tuning step of Depth Anything V2 in PyTorch (transformers): the baseline
for ``depthkit bench --finetune-step``.

    bench_finetune_torch.py --model DIR [--img-size 518] [--batch 2] [--runs N] [--warmup N]
        [--threads N] [--json] [--profile]

The same step as depthkit's: the model from DIR with the metric head (sigmoid × 20), random
images in [0, 1] normalised with the ImageNet statistics inside the timed forward, random depths
in (0.5, 10) m with every pixel valid, the official SiLog loss (λ = 0.5), backward, and AdamW
(betas 0.9/0.999, eps 1e-8, weight decay 0.01) with the encoder at 5e-6 and the rest at 10×.
Times are wall-clock milliseconds per phase (``time.perf_counter``); the peak resident memory
is ``VmHWM`` from ``/proc/self/status``. CPU only; deterministic inputs (seed 0). With
``--profile`` the last timed step also runs under ``torch.profiler`` and its operators' self
CPU times go to stderr (the table to set beside ``DEPTHKIT_PROFILE=1 depthkit bench
--finetune-step``).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
import transformers
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def peak_rss_mib() -> float | None:
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def silog(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, lam: float = 0.5) -> torch.Tensor:
    d = torch.log(target[valid]) - torch.log(pred[valid])
    return torch.sqrt(torch.pow(d, 2).mean() - lam * torch.pow(d.mean(), 2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--img-size", type=int, default=518)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--profile", action="store_true", help="profile the last step (stderr)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    transformers.utils.logging.set_verbosity_error()
    cfg = DepthAnythingConfig.from_pretrained(args.model)
    cfg.depth_estimation_type, cfg.max_depth = "metric", 20
    model = DepthAnythingForDepthEstimation.from_pretrained(args.model, config=cfg).float().train()
    params = list(model.named_parameters())
    n_params = sum(p.numel() for _, p in params)
    opt = torch.optim.AdamW(
        [
            {"params": [p for n, p in params if n.startswith("backbone.")], "lr": 5e-6},
            {"params": [p for n, p in params if not n.startswith("backbone.")], "lr": 5e-5},
        ],
        lr=5e-6,
        betas=(0.9, 0.999),
        eps=1e-8,
        weight_decay=0.01,
    )
    b, s = args.batch, args.img_size
    images = torch.rand((b, 3, s, s))
    target = torch.rand((b, s, s)) * 9.5 + 0.5
    valid = torch.ones((b, s, s), dtype=torch.bool)
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    std = torch.tensor(STD).view(1, 3, 1, 1)
    total, fwd, bwd, step = [], [], [], []
    import contextlib
    import sys

    n = args.warmup + args.runs
    for i in range(n):
        last = args.profile and i == n - 1
        prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) if last else contextlib.nullcontext()
        prof.__enter__()
        opt.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        pred = model(pixel_values=(images - mean) / std).predicted_depth
        loss = silog(pred, target, valid)
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        prof.__exit__(None, None, None)
        if last:
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=40), file=sys.stderr)
        if i >= args.warmup:
            total.append((t3 - t0) * 1e3)
            fwd.append((t1 - t0) * 1e3)
            bwd.append((t2 - t1) * 1e3)
            step.append((t3 - t2) * 1e3)
    out = {
        "what": f"finetune-step torch {args.model} {b}x3x{s}x{s}",
        "img_size": s,
        "batch": b,
        "params": n_params,
        "median_ms": statistics.median(total),
        "min_ms": min(total),
        "max_ms": max(total),
        "forward_ms": statistics.median(fwd),
        "backward_ms": statistics.median(bwd),
        "adam_ms": statistics.median(step),
        "peak_rss_mib": peak_rss_mib(),
        "runs": args.runs,
        "warmup": args.warmup,
        "threads": args.threads,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "platform": platform.platform(),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{out['what']} ({n_params} parameters, {args.threads} threads, {args.runs} runs): median "
            f"{out['median_ms']:.1f} ms (forward {out['forward_ms']:.1f}, backward {out['backward_ms']:.1f}, "
            f"AdamW {out['adam_ms']:.1f}), peak RSS {out['peak_rss_mib']:.0f} MiB"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
