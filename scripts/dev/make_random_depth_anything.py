#!/usr/bin/env python3
"""Write a Depth Anything V2 model folder (-hf layout) with transformers' own random
initialisation: the starting point of "fine-tuning a random-initialised model" (issue 18's
learning check in docs/fine-tuning.md), not a pretrained checkpoint.

    /work/pyref/bin/python scripts/dev/make_random_depth_anything.py --out DIR
        [--hidden 192] [--layers 4] [--heads 3] [--neck 24,48,96,192] [--fusion 32]
        [--metric --max-depth 20] [--seed 0] [--head-bias 1.0]

Unlike scripts/reference/bench_torch.py --make-random-model (which rescales the weights so
that a random forward gives varied outputs, for timing and parity), this keeps
DepthAnythingForDepthEstimation's initialisation as transformers does it (normal(0, 0.02)
linears, the DINOv2 truncated-normal embeddings, LayerScale 1.0), seeded by --seed. The four
backbone features come from evenly spaced layers, as in V2-Small (3, 6, 9, 12 of 12).
Needs torch and transformers.
"""

import argparse
import json
import sys
from pathlib import Path

import torch
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reference"))
from export_depth_anything import PREPROCESSOR_CONFIG  # noqa: E402  (the -hf preprocessing)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="the model folder to write (must not exist)")
    ap.add_argument("--hidden", type=int, default=192, help="the ViT's width (V2-Small: 384)")
    ap.add_argument("--layers", type=int, default=4, help="transformer layers, a multiple of 4 (V2-Small: 12)")
    ap.add_argument("--heads", type=int, default=3, help="attention heads (V2-Small: 6)")
    ap.add_argument("--neck", default="24,48,96,192", help="the four reassemble widths (V2-Small: 48,96,192,384)")
    ap.add_argument("--fusion", type=int, default=32, help="the fusion width (V2-Small: 64)")
    ap.add_argument("--metric", action="store_true", help="a metric head (sigmoid × --max-depth)")
    ap.add_argument("--max-depth", type=int, default=20, help="the metric head's maximum, whole metres")
    ap.add_argument("--seed", type=int, default=0, help="torch's seed for the initialisation")
    ap.add_argument(
        "--head-bias",
        type=float,
        default=None,
        help="set the head's last bias (head.conv3.bias) to this: with transformers' init a relative "
        "head's output starts near 0, where Adam's first steps can push every pixel below its final "
        "ReLU for good (a dead head); 1.0 starts it positive",
    )
    args = ap.parse_args()
    if args.out.exists():
        ap.error(f"{args.out} exists; choose a new folder")
    if args.layers % 4:
        ap.error("--layers must be a multiple of 4 (four features are read)")
    neck = [int(v) for v in args.neck.split(",")]
    step = args.layers // 4
    backbone = Dinov2Config(
        hidden_size=args.hidden,
        num_hidden_layers=args.layers,
        num_attention_heads=args.heads,
        mlp_ratio=4,
        image_size=518,
        patch_size=14,
        out_indices=[step, 2 * step, 3 * step, 4 * step],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    extra = dict(depth_estimation_type="metric", max_depth=args.max_depth) if args.metric else {}
    cfg = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=args.hidden,
        neck_hidden_sizes=neck,
        fusion_hidden_size=args.fusion,
        head_hidden_size=32,
        **extra,
    )
    torch.manual_seed(args.seed)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    if args.head_bias is not None:
        with torch.no_grad():
            model.head.conv3.bias.fill_(args.head_bias)
    args.out.mkdir(parents=True)
    model.save_pretrained(args.out)
    (args.out / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR_CONFIG, indent=2) + "\n")
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote a random-initialised Depth Anything V2 ({n:,} parameters, seed {args.seed}) to {args.out}")


if __name__ == "__main__":
    main()
