"""Export one metric and one relative fine-tuning step of a tiny random Depth Anything V2, for the Rust parity test.

The recipe is the official one (Depth-Anything-V2 `metric_depth/train.py` and `util/loss.py`,
read at commit a561b84; this script reimplements it for the transformers model):

* prediction: `DepthAnythingForDepthEstimation(..., depth_estimation_type="metric")`'s
  `predicted_depth` (sigmoid × max_depth), [B, H, W];
* valid pixels: `(valid_mask == 1) & (depth >= min_depth) & (depth <= max_depth)`;
* loss: SiLog with λ = 0.5, `sqrt(mean(d²) − λ·mean(d)²)`, `d = log(target) − log(pred)` over the
  valid pixels of the whole batch;
* AdamW (betas 0.9, 0.999, eps 1e-8, weight decay 0.01) with two groups: the encoder
  (`pretrained.*` upstream, `backbone.*` here) at `lr`, the decoder (everything else) at 10 × lr.
  Upstream sets the polynomial schedule after each step, so the first step runs at the base lr.

Outputs (default `crates/depthkit/tests/fixtures/finetune_step/`, rewritten on each run):

* `config.json`, `model.safetensors`: the model before the step (`save_pretrained`, -hf legacy
  names: `attention.attention.{query,key,value}`, `attention.output.dense`).
* `batch.safetensors`: `pixel_values` f32 [2, 3, 42, 56], `depth` f32 [2, 42, 56],
  `valid_mask` f32 (0/1) [2, 42, 56].
* `grads.safetensors`: `f32.<name>` (the float32 step) and `f64.<name>` (the same model and batch
  in float64, with the position table resized in float64 too: transformers casts it to float32)
  for every parameter with a gradient, under the checkpoint names.
* `after_step.safetensors`: selected parameters after the f32 AdamW step.
* `ssi_grads.safetensors`: the relative step's gradients (`f32.<name>`, `f64.<name>`): the same
  weights under the relative head, the SSI loss (`ssi` below) on the same batch.
* `manifest.json`: versions, seeds, the recipe's numbers, both losses, the loss after the step
  and the f32-vs-f64 gradient differences torch itself shows.

Deterministic (fixed seeds, one thread). Run with the reference environment:
`/work/pyref/bin/python scripts/reference/export_finetune_step.py` (a few seconds).
"""

import argparse
import json
import math
import platform
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import safetensors
import safetensors.torch
import torch
import transformers
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from export_depth_anything import calibrate_head, randomize  # noqa: E402  (the fixtures' init)

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/depthkit/tests/fixtures/finetune_step"

SEED_WEIGHTS = 20251201
SEED_BATCH = 20251202
TORCH_THREADS = 1

BATCH, HEIGHT, WIDTH = 2, 42, 56  # a 3 × 4 patch grid: the 7 × 7 position table is interpolated
MAX_DEPTH, MIN_DEPTH = 20, 0.001  # transformers types max_depth as an int
LAMBDA = 0.5
LR = 1e-4  # larger than upstream's 5e-6 so that the step is visible in f32 weights
HEAD_LR_MULT = 10.0
WEIGHT_DECAY = 0.01
BETAS = (0.9, 0.999)
EPS = 1e-8
SSI_TRIM = 0.2
SSI_GRADIENT = 0.5

# Parameters whose post-step values are exported (both groups, every kind of layer).
AFTER_STEP = [
    "backbone.embeddings.position_embeddings",
    "backbone.embeddings.patch_embeddings.projection.weight",
    "backbone.encoder.layer.0.attention.attention.query.weight",
    "backbone.encoder.layer.1.norm2.bias",
    "backbone.encoder.layer.3.layer_scale2.lambda1",
    "neck.reassemble_stage.layers.0.resize.weight",
    "neck.fusion_stage.layers.2.residual_layer2.convolution1.weight",
    "head.conv3.bias",
]

# transformers 5 in-memory names -> the checkpoint (save_pretrained) names.
RENAMES = [
    (".attention.q_proj.", ".attention.attention.query."),
    (".attention.k_proj.", ".attention.attention.key."),
    (".attention.v_proj.", ".attention.attention.value."),
    (".attention.o_proj.", ".attention.output.dense."),
]


def checkpoint_name(name: str) -> str:
    for a, b in RENAMES:
        name = name.replace(a, b)
    return name


def config(kind: str = "metric") -> DepthAnythingConfig:
    backbone = Dinov2Config(
        hidden_size=24,
        num_hidden_layers=4,
        num_attention_heads=2,
        mlp_ratio=4,
        image_size=98,
        patch_size=14,
        out_indices=[1, 2, 3, 4],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    return DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=24,
        neck_hidden_sizes=[8, 12, 16, 24],
        fusion_hidden_size=8,
        head_hidden_size=4,
        depth_estimation_type=kind,
        max_depth=MAX_DEPTH if kind == "metric" else 1,
    )


def batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(SEED_BATCH)
    pixel_values = torch.randn((BATCH, 3, HEIGHT, WIDTH), generator=g)
    # Depths from 0 to 25 m: zeros (below min_depth) and values above max_depth are invalid.
    depth = torch.rand((BATCH, HEIGHT, WIDTH), generator=g) * 25.0
    depth[:, :3, :] = 0.0
    valid = (torch.rand((BATCH, HEIGHT, WIDTH), generator=g) > 0.1).float()
    return {"pixel_values": pixel_values, "depth": depth, "valid_mask": valid}


def silog(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """`util/loss.py`'s SiLogLoss, restated."""
    diff_log = torch.log(target[valid]) - torch.log(pred[valid])
    return torch.sqrt(torch.pow(diff_log, 2).mean() - LAMBDA * torch.pow(diff_log.mean(), 2))


def loss_of(model, b: dict[str, torch.Tensor], dtype) -> torch.Tensor:
    pred = model(pixel_values=b["pixel_values"].to(dtype)).predicted_depth
    depth = b["depth"].to(dtype)
    valid = (b["valid_mask"] == 1) & (depth >= MIN_DEPTH) & (depth <= MAX_DEPTH)
    return silog(pred, depth, valid)


def ssi(pred: torch.Tensor, depth: torch.Tensor, scored: torch.Tensor) -> torch.Tensor:
    """The relative recipe's loss (MiDaS's scale-and-shift-invariant loss, as depthkit states it
    in `train/finetune_loss.rs`): per image the least-squares scale and shift of the prediction
    onto the disparity `1 / depth` on the scored pixels (differentiated through), the absolute
    residuals without each image's largest SSI_TRIM fraction, summed over the batch over its
    kept pixels; plus SSI_GRADIENT × MiDaS's gradient matching over 4 scales of the residual."""
    m = scored.to(pred.dtype)
    disp = torch.where(scored, 1.0 / torch.where(scored, depth, torch.ones_like(depth)), torch.zeros_like(depth))
    a00 = (m * pred * pred).sum((1, 2))
    a01 = (m * pred).sum((1, 2))
    a11 = m.sum((1, 2))
    b0 = (m * pred * disp).sum((1, 2))
    b1 = (m * disp).sum((1, 2))
    det = a00 * a11 - a01 * a01
    s = (a11 * b0 - a01 * b1) / det
    t = (a00 * b1 - a01 * b0) / det
    residual = (s[:, None, None] * pred + t[:, None, None] - disp) * m
    kept = torch.zeros_like(m)
    for i in range(pred.shape[0]):
        idx = scored[i].flatten().nonzero().squeeze(1)
        vals = residual[i].flatten()[idx].detach().abs()
        keep = len(idx) - math.floor(len(idx) * SSI_TRIM)
        order = torch.argsort(vals, stable=True)[:keep]
        kept[i].view(-1)[idx[order]] = 1.0
    data = (residual.abs() * kept).sum() / kept.sum()
    reg = 0.0
    for k in range(4):
        step = 2**k
        r, mk = residual[:, ::step, ::step], m[:, ::step, ::step]
        gx = (r[:, :, 1:] - r[:, :, :-1]).abs() * mk[:, :, 1:] * mk[:, :, :-1]
        gy = (r[:, 1:, :] - r[:, :-1, :]).abs() * mk[:, 1:, :] * mk[:, :-1, :]
        reg = reg + (gx.sum() + gy.sum()) / mk.sum()
    return data + SSI_GRADIENT * reg


def ssi_loss_of(model, b: dict[str, torch.Tensor], dtype) -> torch.Tensor:
    pred = model(pixel_values=b["pixel_values"].to(dtype)).predicted_depth
    depth = b["depth"].to(dtype)
    scored = (b["valid_mask"] == 1) & (depth >= MIN_DEPTH) & (depth <= MAX_DEPTH)
    return ssi(pred, depth, scored)


def interpolate_in_own_dtype(self, embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Dinov2Embeddings.interpolate_pos_encoding without its cast to float32, for the float64
    twin only: transformers resizes the position table in float32 whatever the model's dtype,
    which would put float32 rounding into the float64 reference. The float32 model is
    unchanged."""
    pos = self.position_embeddings
    n = int(round((pos.shape[1] - 1) ** 0.5))
    if embeddings.shape[1] - 1 == n * n and height == width:
        return pos
    p = self.patch_embeddings.patch_size[0]
    grid = pos[:, 1:].reshape(1, n, n, -1).permute(0, 3, 1, 2)
    grid = torch.nn.functional.interpolate(
        grid, size=(height // p, width // p), mode="bicubic", align_corners=False
    )
    return torch.cat((pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, pos.shape[-1])), dim=1)


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-300))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    out = ap.parse_args().out
    torch.set_num_threads(TORCH_THREADS)
    torch.use_deterministic_algorithms(True)
    transformers.utils.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()

    torch.manual_seed(SEED_WEIGHTS)
    model = DepthAnythingForDepthEstimation(config())
    randomize(model, SEED_WEIGHTS)
    b = batch()
    calib = calibrate_head(model, (0.0, 0.8), [b["pixel_values"]])
    model.train()  # no dropout, drop-path or batch norm in this model: the same as eval

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    model.save_pretrained(str(out))
    on_disk = set(safetensors.safe_open(str(out / "model.safetensors"), "pt").keys())
    names = {n: checkpoint_name(n) for n, _ in model.named_parameters()}
    assert set(names.values()) == on_disk, sorted(set(names.values()) ^ on_disk)
    safetensors.torch.save_file({k: v.contiguous() for k, v in b.items()}, str(out / "batch.safetensors"))

    # The f64 twin: the same weights and batch in float64.
    model64 = DepthAnythingForDepthEstimation(config()).double()
    model64.load_state_dict({k: v.double() for k, v in model.state_dict().items()})
    model64.train()
    emb = model64.backbone.embeddings
    emb.interpolate_pos_encoding = types.MethodType(interpolate_in_own_dtype, emb)
    loss64 = loss_of(model64, b, torch.float64)
    loss64.backward()

    loss32 = loss_of(model, b, torch.float32)
    loss32.backward()

    grads, diffs = {}, {}
    for n, p in model.named_parameters():
        p64 = dict(model64.named_parameters())[n]
        if p.grad is None:
            assert p64.grad is None, n
            continue
        grads[f"f32.{names[n]}"] = p.grad.detach().contiguous()
        grads[f"f64.{names[n]}"] = p64.grad.detach().contiguous()
        diffs[names[n]] = rel(p.grad, p64.grad)
    no_grad = sorted(names[n] for n, p in model.named_parameters() if p.grad is None)
    safetensors.torch.save_file(grads, str(out / "grads.safetensors"))

    # The relative step: the same weights under the relative head (ReLU), the SSI loss.
    rel_grads, rel_losses = {}, {}
    for dtype, tag in ((torch.float32, "f32"), (torch.float64, "f64")):
        relative = DepthAnythingForDepthEstimation(config("relative")).to(dtype)
        relative.load_state_dict({k: v.detach().clone().to(dtype) for k, v in model.state_dict().items()})
        relative.train()
        if dtype == torch.float64:
            emb = relative.backbone.embeddings
            emb.interpolate_pos_encoding = types.MethodType(interpolate_in_own_dtype, emb)
        l = ssi_loss_of(relative, b, dtype)
        l.backward()
        rel_losses[tag] = float(l.detach())
        for n, p in relative.named_parameters():
            if p.grad is not None:
                rel_grads[f"{tag}.{names[n]}"] = p.grad.detach().contiguous()
    safetensors.torch.save_file(rel_grads, str(out / "ssi_grads.safetensors"))

    encoder = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    decoder = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    opt = torch.optim.AdamW(
        [{"params": encoder, "lr": LR}, {"params": decoder, "lr": LR * HEAD_LR_MULT}],
        lr=LR,
        betas=BETAS,
        eps=EPS,
        weight_decay=WEIGHT_DECAY,
    )
    opt.step()
    params = {names[n]: p for n, p in model.named_parameters()}
    after = {k: params[k].detach().contiguous() for k in AFTER_STEP}
    safetensors.torch.save_file(after, str(out / "after_step.safetensors"))
    with torch.no_grad():
        loss_after = float(loss_of(model, b, torch.float32))

    valid = (b["valid_mask"] == 1) & (b["depth"] >= MIN_DEPTH) & (b["depth"] <= MAX_DEPTH)
    key_bias = {k: v for k, v in diffs.items() if k.endswith("key.bias")}
    worst = max((v, k) for k, v in diffs.items() if k not in key_bias)
    manifest = {
        "generator": "scripts/reference/export_finetune_step.py",
        "official_recipe": {
            "repository": "https://github.com/DepthAnything/Depth-Anything-V2",
            "commit": "a561b84",
            "files": ["metric_depth/train.py", "metric_depth/util/loss.py"],
        },
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
            "platform": platform.platform(),
            "torch_threads": TORCH_THREADS,
        },
        "seeds": {"weights": SEED_WEIGHTS, "batch": SEED_BATCH},
        "head_calibration": calib,
        "recipe": {
            "loss": "silog",
            "lambda": LAMBDA,
            "min_depth": MIN_DEPTH,
            "max_depth": MAX_DEPTH,
            "optimizer": "AdamW",
            "lr_encoder": LR,
            "lr_decoder": LR * HEAD_LR_MULT,
            "encoder_prefix": "backbone.",
            "betas": list(BETAS),
            "eps": EPS,
            "weight_decay": WEIGHT_DECAY,
        },
        "batch": {"shape": [BATCH, 3, HEIGHT, WIDTH], "valid_pixels": int(valid.sum())},
        "relative_step": {
            "loss": "ssi",
            "head": "relative (ReLU), the same weights",
            "trim": SSI_TRIM,
            "gradient_weight": SSI_GRADIENT,
            "gradient_scales": 4,
            "loss_f32": rel_losses["f32"],
            "loss_f64": rel_losses["f64"],
            "gradients": "ssi_grads.safetensors (f32.<name>, f64.<name>)",
        },
        "loss_f32": float(loss32.detach()),
        "loss_f64": float(loss64.detach()),
        "f64_twin": "the float64 model resizes the position table in float64 (transformers: float32)",
        "loss_after_step_f32": loss_after,
        "parameters": len(names),
        "without_gradient": no_grad,
        "torch_f32_vs_f64_gradient": {
            "worst": {"name": worst[1], "relative": worst[0]},
            "key_biases": "zero in exact arithmetic (the softmax cancels them); noise in both",
        },
        "after_step": AFTER_STEP,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"loss f32 {float(loss32.detach()):.9f}, f64 {float(loss64.detach()):.12f}, after the step {loss_after:.9f}")
    print(f"valid pixels {int(valid.sum())}; no gradient: {no_grad}")
    print(f"torch f32 vs f64 gradients: worst {worst[0]:.2e} ({worst[1]})")
    assert math.isfinite(float(loss32.detach())) and loss_after < float(loss32.detach())
    return 0


if __name__ == "__main__":
    sys.exit(main())
