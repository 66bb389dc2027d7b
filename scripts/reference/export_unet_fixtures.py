#!/usr/bin/env python3
"""Reference fixtures for depthkit's ResNet U-Net, loss and Keras-style Adam (PyTorch).

Builds the tutorial's architecture in PyTorch -- torchvision ResNet18 encoder (`encoder.*`),
U-Net decoder with widths (1024, 512, 256, 128, 64) / WIDTH_SCALE (`decoder.stages.{i}.conv{1,2}`,
`decoder.head`), ImageNet normalisation inside the model -- and records, for one batch of
2 x 3 x 64 x 64:

  * the eval-mode forward output (BatchNorm running statistics),
  * the train-mode forward output, the masked loss (MSE + 0.1 Huber over valid pixels) and the
    tutorial's unmasked loss,
  * gradients of selected parameters in full, and summary statistics of every gradient,
  * the weights after one Adam step with Keras 3's formula (selected in full, statistics of the
    update of every parameter) and every BatchNorm running statistic after the step,
  * a max-pool (3x3, stride 2, padding 1) forward/backward with ties,
  * the state-dict layout (names and shapes) of torchvision ResNet18 and ResNet50.

Precision: the gradient and Adam checks run in **float64** on both sides. In float32 the two
frameworks agree to ~1e-6 on activations, but a ReLU input (or a max-pool runner-up) that lies
within that noise of its kink flips the mask and changes single gradient elements by their full
size (this batch has a layer1.0.bn1 output of 3e-8). Gradients are discontinuous there; forward
values are not, so the float32 forward outputs and losses are checked too (`*_f32`), from the
same initial state rounded to float32.

Initial parameters are *not* stored: they are a pure function of (name, element index) -- a
splitmix64 hash, see `hash_uniform` -- which the Rust test recomputes bit for bit from the
`init_spec` in manifest.json. This keeps the fixtures small (an 11M-parameter ResNet18 would be
90 MB in float64). BatchNorm running statistics of the initial state are non-trivial (one
train-mode pass over a warm-up batch with cumulative averaging) and are stored
(`state0.safetensors`, float64). The batch is drawn in float32 (exactly representable in both).

Usage:  /work/pyref/bin/python scripts/reference/export_unet_fixtures.py [OUT_DIR]
Default OUT_DIR: crates/depthkit/tests/fixtures/unet. Deterministic (fixed seeds, 1 thread).
"""

import copy
import json
import math
import os
import platform
import sys

import numpy as np
import safetensors
import safetensors.torch
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

from unet_torch import ResNetUNet, huber, masked_loss  # noqa: E402  (same folder)

WIDTH_SCALE = 8
WIDTHS = [w // WIDTH_SCALE for w in (1024, 512, 256, 128, 64)]
BATCH, H, W = 2, 64, 64
DATA_SEED = 1234
INIT_SEED = 42  # mixed into every parameter's hash
# Keras 3 Adam defaults.
LR, BETA1, BETA2, EPS = 1e-3, 0.9, 0.999, 1e-7

SELECTED = [
    "encoder.conv1.weight",
    "encoder.bn1.weight",
    "encoder.bn1.bias",
    "encoder.layer1.0.conv1.weight",
    "encoder.layer2.0.downsample.0.weight",
    "encoder.layer2.0.downsample.1.weight",
    "encoder.layer3.1.bn2.bias",
    "encoder.layer4.1.bn2.weight",
    "encoder.layer4.1.bn2.bias",
    "decoder.stages.0.conv1.bias",
    "decoder.stages.2.conv2.weight",
    "decoder.stages.4.conv2.weight",
    "decoder.head.weight",
    "decoder.head.bias",
]

M64 = (1 << 64) - 1


def fnv1a64(s: str) -> int:
    h = 0xCBF29CE484222325
    for b in s.encode():
        h = ((h ^ b) * 0x100000001B3) & M64
    return h


def hash_uniform(name: str, n: int, seed: int = INIT_SEED) -> np.ndarray:
    """u_i in [0, 1), f64: splitmix64 finaliser of fnv1a64(name) ^ seed + (i + 1) * golden."""
    key = np.uint64((fnv1a64(name) ^ seed) & M64)
    i = np.arange(1, n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = key + i * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (2.0 ** -53)


def init_rule(name: str, shape) -> tuple:
    """(offset, scale): value = offset + scale * (2u - 1), in float64."""
    if name.startswith("decoder.") and name.endswith(".weight"):
        rf = int(np.prod(shape[2:]))
        return 0.0, math.sqrt(6.0 / (shape[1] * rf + shape[0] * rf))  # Glorot uniform
    if name.startswith("decoder.") and name.endswith(".bias"):
        return 0.0, 0.05
    if len(shape) == 4:  # encoder conv: variance of Kaiming normal fan-out
        return 0.0, math.sqrt(6.0 / (shape[0] * int(np.prod(shape[2:]))))
    if name.endswith(".weight"):  # BatchNorm gamma
        return 1.0, 0.2
    if name.endswith(".bias"):  # BatchNorm beta
        return 0.0, 0.1
    raise ValueError(name)


# The ResNet U-Net and its masked loss live in unet_torch.py, shared with the benchmark script.


def unmasked_loss(pred, target):
    d = pred - target
    return (d * d).mean() + 0.1 * huber(d).mean()


def stats(t):
    t = t.detach().double()
    return {
        "sum": t.sum().item(),
        "abs_sum": t.abs().sum().item(),
        "l2": t.norm().item(),
        "max_abs": t.abs().max().item(),
    }


def hashed_init(model):
    """Sets every parameter to offset + scale * (2u - 1) (init_rule, hash_uniform); returns the spec."""
    init_spec = []
    with torch.no_grad():
        for name, p in model.named_parameters():
            shape = list(p.shape)
            offset, scale = init_rule(name, shape)
            u = hash_uniform(name, p.numel())
            p.copy_(torch.from_numpy((offset + scale * (2.0 * u - 1.0)).reshape(shape)))
            init_spec.append({"name": name, "shape": shape, "offset": offset, "scale": scale})
    return init_spec


def init_model():
    model = ResNetUNet("resnet18", WIDTHS).double()
    return model, hashed_init(model)


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "crates/depthkit/tests/fixtures/unet"
    os.makedirs(out, exist_ok=True)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model, init_spec = init_model()
    params0 = {n: p.detach().clone() for n, p in model.named_parameters()}

    g = torch.Generator().manual_seed(DATA_SEED)
    warmup = torch.rand(BATCH, 3, H, W, generator=g)
    images = torch.rand(BATCH, 3, H, W, generator=g)
    targets = torch.log(0.5 + 9.5 * torch.rand(BATCH, 1, H, W, generator=g))
    masks = (torch.rand(BATCH, 1, H, W, generator=g) < 0.8).float()
    targets = torch.where(masks > 0.5, targets, torch.full_like(targets, -5.0))  # masked garbage
    images64, targets64, masks64 = images.double(), targets.double(), masks.double()

    # Non-trivial running statistics: one cumulative-average train pass on the warm-up batch.
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    for m in bns:
        m.momentum = None
    model.train()
    with torch.no_grad():
        model(warmup.double())
    for m in bns:
        m.momentum = 0.1
    buffers0 = {n: b.detach().clone() for n, b in model.named_buffers() if "running" in n}

    # Float32 forward checks from the same state rounded to float32.
    m32 = copy.deepcopy(model).float()
    with torch.no_grad():
        m32.eval()
        eval_pred_f32 = m32(images)
        m32.train()
        train_pred_f32 = m32(images)
        loss_f32 = masked_loss(train_pred_f32, targets, masks).item()
        loss_unmasked_f32 = unmasked_loss(train_pred_f32, targets).item()
    del m32

    # Eval-mode forward.
    model.eval()
    with torch.no_grad():
        eval_pred = model(images64)

    # One train step.
    model.train()
    pred = model(images64)
    loss = masked_loss(pred, targets64, masks64)
    loss_unmasked = unmasked_loss(pred.detach(), targets64)
    loss.backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters()}
    t = 1
    alpha = LR * math.sqrt(1 - BETA2**t) / (1 - BETA1**t)
    with torch.no_grad():
        for n, p in model.named_parameters():
            gr = grads[n]
            m = torch.zeros_like(p) + (gr - 0.0) * (1 - BETA1)
            v = torch.zeros_like(p) + (gr * gr - 0.0) * (1 - BETA2)
            p.sub_((m * alpha) / (torch.sqrt(v) + EPS))
    buffers1 = {n: b.detach().clone() for n, b in model.named_buffers() if "running" in n}

    # Max-pool with ties (values on a coarse grid) and a random upstream gradient.
    xp = (torch.randint(-3, 4, (2, 3, 9, 8), generator=g).float() / 2).requires_grad_(True)
    yp = F.max_pool2d(xp, 3, 2, 1)
    up = torch.randn(yp.shape, generator=g)
    (yp * up).sum().backward()

    tensors = {
        "eval_pred": eval_pred,
        "train_pred": pred.detach(),
        "eval_pred_f32": eval_pred_f32,
        "train_pred_f32": train_pred_f32,
        "maxpool.x": xp.detach(),
        "maxpool.y": yp.detach(),
        "maxpool.upstream": up,
        "maxpool.dx": xp.grad,
    }
    for n in SELECTED:
        tensors[f"grad.{n}"] = grads[n]
        if model.get_parameter(n).numel() <= 10_000:  # big ones: update_stats only (size)
            tensors[f"updated.{n}"] = model.get_parameter(n).detach()
    for n, b in buffers1.items():
        tensors[f"buffers_after.{n}"] = b
    safetensors.torch.save_file({k: v.contiguous() for k, v in tensors.items()}, f"{out}/expected.safetensors")
    safetensors.torch.save_file({"images": images, "targets": targets, "masks": masks}, f"{out}/batch.safetensors")
    safetensors.torch.save_file({k: v.contiguous() for k, v in buffers0.items()}, f"{out}/state0.safetensors")

    grad_stats = {n: stats(gr) for n, gr in grads.items()}
    update_stats = {n: stats(p.detach() - params0[n]) for n, p in model.named_parameters()}

    def layout(m):
        return {k: list(v.shape) for k, v in m.state_dict().items()}

    with open(f"{out}/torchvision_resnet_keys.json", "w") as f:
        json.dump(
            {
                "resnet18": layout(torchvision.models.resnet18(weights=None)),
                "resnet50": layout(torchvision.models.resnet50(weights=None)),
            },
            f,
            indent=0,
            sort_keys=True,
        )
    manifest = {
        "generator": "scripts/reference/export_unet_fixtures.py",
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
        },
        "model": {"encoder": "resnet18", "width_scale": WIDTH_SCALE, "decoder_widths": WIDTHS},
        "batch": {"shape": [BATCH, 3, H, W], "data_seed": DATA_SEED, "valid_fraction": masks.mean().item()},
        "init": {
            "seed": INIT_SEED,
            "hash": "u = (splitmix64_mix((fnv1a64(name) ^ seed) + (i + 1) * 0x9E3779B97F4A7C15) >> 11) * 2^-53; "
            "value = offset + scale * (2u - 1) in float64",
            "buffers": "state0.safetensors: BatchNorm running stats after one cumulative train pass on a warm-up batch",
        },
        "init_spec": init_spec,
        "dtype": "float64 for the step (gradients, Adam, running stats); *_f32 entries in float32",
        "adam": {"lr": LR, "beta1": BETA1, "beta2": BETA2, "eps": EPS, "weight_decay": 0.0, "formula": "keras 3"},
        "loss_masked": loss.item(),
        "loss_unmasked": loss_unmasked.item(),
        "loss_masked_f32": loss_f32,
        "loss_unmasked_f32": loss_unmasked_f32,
        "selected": SELECTED,
        "grad_stats": grad_stats,
        "update_stats": update_stats,
    }
    with open(f"{out}/manifest.json", "w") as f:
        json.dump(manifest, f, indent=1)
    print(f"loss {loss.item():.10f}  unmasked {loss_unmasked.item():.10f}  f32 {loss_f32:.6f} -> {out}")


if __name__ == "__main__":
    main()
