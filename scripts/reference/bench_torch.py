#!/usr/bin/env python3
"""Time Depth Anything V2 in PyTorch (transformers), as the baseline for the Rust port.

Two modes:

* benchmark: ``bench_torch.py --model DIR [--size 518x686] [--runs 10] [--warmup 2]
  [--threads 2] [--dtype fp32|bf16] [--json] [--image FILE]``
  times ``model(pixel_values)`` under ``torch.inference_mode()`` on a seeded random input of
  ``--size`` (HEIGHTxWIDTH of pixel_values, i.e. already a multiple of 14), or with ``--image``
  the whole ``pipeline("depth-estimation")(FILE)`` call (load, preprocess, forward,
  post-process). ``--dtype bf16`` runs under CPU autocast to bfloat16.
* model writer: ``bench_torch.py --make-random-model {small,base,large} --out DIR``
  writes a random-weight model with the real V2 Small/Base/Large -hf config, in the -hf layout
  (``save_pretrained``: legacy attention names on disk) plus the V2 ``preprocessor_config.json``,
  so that the Rust side can benchmark the same architecture without downloading weights.

Only CPU is used. Times are wall-clock milliseconds per call (``time.perf_counter``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

# Real V2 -hf geometry (docs/reference/depth-anything-v2.md §2.1).
VARIANTS = {
    "small": dict(hidden=384, layers=12, heads=6, out_indices=[3, 6, 9, 12], neck=[48, 96, 192, 384], fusion=64),
    "base": dict(hidden=768, layers=12, heads=12, out_indices=[3, 6, 9, 12], neck=[96, 192, 384, 768], fusion=128),
    "large": dict(
        hidden=1024, layers=24, heads=16, out_indices=[5, 12, 18, 24], neck=[256, 512, 1024, 1024], fusion=256
    ),
}
RANDOM_MODEL_SEED = 4242
INPUT_SEED = 0


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, e.g. 518x686, got {text!r}") from None
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return h, w


def make_random_model(variant: str, out: Path) -> None:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from export_depth_anything import PREPROCESSOR_CONFIG, calibrate_head, randomize

    v = VARIANTS[variant]
    backbone = Dinov2Config(
        hidden_size=v["hidden"],
        num_hidden_layers=v["layers"],
        num_attention_heads=v["heads"],
        mlp_ratio=4,
        image_size=518,
        patch_size=14,
        out_indices=v["out_indices"],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    cfg = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=v["hidden"],
        neck_hidden_sizes=v["neck"],
        fusion_hidden_size=v["fusion"],
        head_hidden_size=32,
    )
    torch.manual_seed(RANDOM_MODEL_SEED)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    randomize(model, RANDOM_MODEL_SEED)
    # Same recipe as the tiny fixtures: make the relative output mostly positive and varied.
    g = torch.Generator().manual_seed(RANDOM_MODEL_SEED + 1)
    calibrate_head(model, (2.5, 1.0), [torch.randn(1, 3, 518, 518, generator=g)])
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    (out / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR_CONFIG, indent=2) + "\n")
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote random-weight V2-{variant} ({n:,} parameters, seed {RANDOM_MODEL_SEED}) to {out}")


def summarize(times_ms: list[float]) -> dict:
    return {
        "median_ms": statistics.median(times_ms),
        "min_ms": min(times_ms),
        "max_ms": max(times_ms),
    }


def bench(args: argparse.Namespace) -> dict:
    import transformers
    from transformers import DepthAnythingForDepthEstimation, pipeline

    transformers.utils.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    torch.set_num_threads(args.threads)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.dtype == "bf16")
    if args.image is not None:
        pipe = pipeline("depth-estimation", model=str(args.model), device="cpu")
        if args.dtype == "bf16":
            # Post-processing goes through numpy, which has no bfloat16: hand it f32.
            def to_f32(module, inputs, output):
                output.predicted_depth = output.predicted_depth.float()
                return output

            pipe.model.register_forward_hook(to_f32)

        def call():
            with torch.inference_mode(), autocast:
                pipe(str(args.image))

        from transformers.image_utils import load_image

        w, h = load_image(str(args.image)).size
        size = f"image {w}x{h} (WxH)"
    else:
        model = DepthAnythingForDepthEstimation.from_pretrained(args.model).eval()
        h, w = args.size
        g = torch.Generator().manual_seed(INPUT_SEED)
        x = torch.randn(1, 3, h, w, generator=g)

        def call():
            with torch.inference_mode(), autocast:
                model(pixel_values=x)

        size = f"{h}x{w}"
    for _ in range(args.warmup):
        call()
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        call()
        times.append((time.perf_counter() - t0) * 1e3)
    return {**summarize(times), "runs": args.runs, "size": size, "threads": args.threads, "dtype": args.dtype}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="model directory (config.json, model.safetensors, ...)")
    ap.add_argument("--size", type=parse_size, default=(518, 686), help="pixel_values HEIGHTxWIDTH (default 518x686)")
    ap.add_argument("--runs", type=int, default=10, help="timed runs (default 10)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed warm-up runs (default 2)")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="bf16 = CPU autocast")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    ap.add_argument("--image", type=Path, help="time the whole pipeline on this image instead")
    ap.add_argument("--make-random-model", choices=sorted(VARIANTS), help="write a random-weight model and exit")
    ap.add_argument("--out", type=Path, help="output directory for --make-random-model")
    args = ap.parse_args()

    if args.make_random_model:
        if args.out is None:
            ap.error("--make-random-model needs --out DIR")
        make_random_model(args.make_random_model, args.out)
        return 0
    if args.model is None:
        ap.error("--model DIR is required (or use --make-random-model)")
    if args.runs < 1 or args.warmup < 0 or args.threads < 1:
        ap.error("--runs and --threads must be >= 1, --warmup >= 0")
    if args.image is not None and not args.image.is_file():
        ap.error(f"--image {args.image}: no such file")
    result = bench(args)
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{args.model} {result['size']} {result['dtype']} threads={result['threads']} "
            f"runs={result['runs']}: median {result['median_ms']:.2f} ms, "
            f"min {result['min_ms']:.2f} ms, max {result['max_ms']:.2f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
