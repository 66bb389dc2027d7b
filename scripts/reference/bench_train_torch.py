#!/usr/bin/env python3
"""Time one training step of the tutorial's ResNet U-Net in PyTorch: the baseline for
``depthkit bench --train-step``.

    bench_train_torch.py [--encoder resnet18|resnet34|resnet50] [--width-scale N] [--img-size S]
        [--batch B] [--runs N] [--warmup N] [--threads N] [--json]

Same architecture as depthkit's ``models::unet`` (and ``export_unet_fixtures.py``): a torchvision
ResNet encoder (random init, train mode: BatchNorm batch statistics), the U-Net decoder (five
stages of nearest ×2 upsampling, concatenated skip, two 3×3 conv + ReLU, widths
1024/512/256/128/64 divided by ``--width-scale``) and a 1×1 head; input normalisation inside the
model; the masked MSE + 0.1·Huber loss; ``torch.optim.Adam(lr=1e-3, eps=1e-7)`` (Keras's
defaults). Data are seeded random tensors (images uniform in [0, 1], targets normal, all-valid
mask). A step is forward + loss + backward + Adam; times are wall-clock milliseconds
(``time.perf_counter``), each phase reported separately, and the peak resident memory is
``VmHWM`` from ``/proc/self/status``. CPU only.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
import torchvision

from unet_torch import DECODER_WIDTHS, ResNetUNet, masked_loss  # noqa: E402  (same folder)

SEED = 0


# The U-Net and its loss live in unet_torch.py, shared with the fixture script.


def peak_rss_mib():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", default="resnet50", choices=["resnet18", "resnet34", "resnet50"])
    ap.add_argument("--width-scale", type=int, default=1)
    ap.add_argument("--img-size", type=int, default=256)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.img_size % 32 or args.img_size <= 0:
        ap.error("--img-size must be a positive multiple of 32")

    torch.set_num_threads(args.threads)
    torch.manual_seed(SEED)
    model = ResNetUNet(args.encoder, [w // args.width_scale for w in DECODER_WIDTHS]).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-7)
    b, s = args.batch, args.img_size
    images = torch.rand(b, 3, s, s)
    targets = torch.randn(b, 1, s, s)
    masks = torch.ones(b, 1, s, s)
    total, fwd, bwd, step = [], [], [], []
    for i in range(args.warmup + args.runs):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = masked_loss(model(images), targets, masks)
        loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if i >= args.warmup:
            total.append((t3 - t0) * 1e3)
            fwd.append((t1 - t0) * 1e3)
            bwd.append((t2 - t1) * 1e3)
            step.append((t3 - t2) * 1e3)
    med = statistics.median
    n_params = sum(p.numel() for p in model.parameters())
    what = f"train-step {args.encoder} /{args.width_scale} {b}x3x{s}x{s}"
    res = {
        "what": what, "encoder": args.encoder, "width_scale": args.width_scale, "img_size": s,
        "batch": b, "params": n_params, "median_ms": med(total), "min_ms": min(total),
        "max_ms": max(total), "forward_ms": med(fwd), "backward_ms": med(bwd), "adam_ms": med(step),
        "peak_rss_mib": peak_rss_mib(), "runs": args.runs, "warmup": args.warmup,
        "threads": torch.get_num_threads(), "dtype": "fp32", "torch": torch.__version__,
        "torchvision": torchvision.__version__, "python": platform.python_version(), "seed": SEED,
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(
            f"{what} ({n_params} parameters, {res['threads']} threads, {args.runs} runs): median "
            f"{res['median_ms']:.1f} ms (forward {res['forward_ms']:.1f}, backward {res['backward_ms']:.1f}, "
            f"adam {res['adam_ms']:.1f}), peak RSS {res['peak_rss_mib']:.0f} MiB"
        )


if __name__ == "__main__":
    main()
