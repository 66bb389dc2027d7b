#!/usr/bin/env python3
"""One self-supervised stereo training step in PyTorch: depthkit's `train --supervision stereo`.

The network is the tutorial's ResNet18 U-Net (unet_torch.py: torchvision encoder, decoder
widths (1024, 512, 256, 128, 64) / WIDTH_SCALE) with Monodepth's disparity heads instead of
the log-depth head: `decoder.disp.{i}` (i = 0 full resolution, then 1/2, 1/4, 1/8), each a 3x3
conv on the output of decoder stage 4 - i to two channels (left, right view), through
MAX_DISP * sigmoid. The loss is Monodepth's, as export_selfsup_fixtures.py writes it (SSIM+L1
appearance with alpha 0.85, edge-aware smoothness 0.1 / r in x and y, left-right consistency,
both views, images area-averaged to each scale), on the left image's predicted disparities,
with the trainer's default warp: border padding (Monodepth2's) instead of Monodepth's zeros.

For one batch of two 64 x 64 stereo pairs (a texture and its shift by a slanted disparity,
with noise), in train mode (BatchNorm batch statistics), this records:

  * float64: every scale's disparities (the full-resolution one by its statistics), the loss and its three terms, the gradients of the
    loss with respect to selected parameters in full and statistics (sum, |sum|, L2, max) of
    the gradient of every parameter;
  * float32: the loss and its terms, from the same initial state rounded to float32
    (gradients are checked in float64 only: a ReLU input within float32 noise of its kink
    flips single gradient elements, see export_unet_fixtures.py);
  * under `full_res` (tensors `full_res.grad.*`): the loss, its terms and the gradients of the
    same step with the trainer's "full_res_scales" (Monodepth2's multi-scale estimation: the
    coarser disparities resized bilinearly to 64 x 64 before the warps);
  * under `elu` (tensors `elu.grad.*`): the same for the default loss with ELU after the
    decoder's convolutions (the trainer's "decoder_elu").

Initial parameters are the hash of export_unet_fixtures.py (`hash_uniform`, `init_rule`), a
pure function of (name, index) that the Rust test recomputes; BatchNorm running statistics
start at PyTorch's defaults (they do not enter a train-mode step). Torch runs on one thread.

    /work/pyref/bin/python scripts/reference/export_stereo_step.py [--out DIR]

Default output: crates/depthkit/tests/fixtures/stereo_step/ (rewritten on each run).
"""

import argparse
import copy
import hashlib
import json
import platform
import shutil
import sys
from pathlib import Path

import numpy as np
import safetensors
import safetensors.torch
import torch
import torch.nn.functional as F
import torchvision
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import export_selfsup_fixtures  # noqa: E402
from export_selfsup_fixtures import monodepth_loss  # noqa: E402
from export_selfsup_fixtures import warp as selfsup_warp  # noqa: E402
from export_unet_fixtures import INIT_SEED, hashed_init  # noqa: E402
from unet_torch import ResNetUNet  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/depthkit/tests/fixtures/stereo_step"

WIDTH_SCALE = 8
WIDTHS = [w // WIDTH_SCALE for w in (1024, 512, 256, 128, 64)]
BATCH, H, W = 2, 64, 64
MAX_DISP = 0.3
SCALES = 4
DATA_SEED = 20261224
TORCH_THREADS = 1
# The trainer's default (StereoTrainConfig::border_padding): the warps read the nearest border
# pixel outside the other view (Monodepth2's padding_mode), not Monodepth's zeros.
PADDING = "border"
# The trainer's "decoder_elu" (ELU after the decoder's convolutions instead of ReLU); off in the
# fixture, set by scripts/dev/stereo_scales.py for runs that use it.
DECODER_ELU = False


def warp(image, shift):
    """export_selfsup_fixtures.warp with PADDING outside the image."""
    return selfsup_warp(image, shift, PADDING)


# monodepth_loss looks `warp` up in its module.
export_selfsup_fixtures.warp = warp

SELECTED = [
    "encoder.bn1.weight",
    "encoder.layer1.0.bn1.bias",
    "encoder.layer4.1.bn2.weight",
    "decoder.stages.0.conv1.bias",
    "decoder.stages.4.conv2.bias",
    "decoder.disp.0.weight",
    "decoder.disp.0.bias",
    "decoder.disp.1.weight",
    "decoder.disp.3.weight",
    "decoder.disp.3.bias",
]


class DisparityUNet(nn.Module):
    """ResNetUNet's encoder and decoder stages, Monodepth's heads on stages 4, 3, 2, 1."""

    def __init__(self):
        super().__init__()
        base = ResNetUNet("resnet18", WIDTHS)
        self.encoder = base.encoder
        self.decoder = base.decoder
        del self.decoder.head
        self.decoder.disp = nn.ModuleList(
            [nn.Conv2d(WIDTHS[4 - i], 2, 3, padding=1) for i in range(SCALES)]
        )
        self.register_buffer("mean", base.mean, persistent=False)
        self.register_buffer("std", base.std, persistent=False)

    def forward(self, x):
        stem, l1, l2, l3, l4 = ResNetUNet.encode(self, x)  # the same attribute names
        y, outs = l4, []
        for stage, skip in zip(self.decoder.stages, [l3, l2, l1, stem, None]):
            y = elu_stage(stage, y, skip) if DECODER_ELU else stage(y, skip)
            outs.append(y)
        self.stage_outputs = outs  # for scripts/dev/stereo_scales.py's probe
        return [MAX_DISP * torch.sigmoid(self.decoder.disp[i](outs[4 - i])) for i in range(SCALES)]


def elu_stage(stage, x, skip):
    """unet_torch.Stage with ELU instead of ReLU (depthkit's DecoderStage::forward_with)."""
    x = F.interpolate(x, scale_factor=2, mode="nearest")
    if skip is not None:
        x = torch.cat([x, skip], 1)
    return F.elu(stage.conv2(F.elu(stage.conv1(x))))


def init_model():
    model = DisparityUNet().double()
    return model, hashed_init(model)


def pair(rng):
    """Two textured 64 x 64 left views and their right views (shift 1.5..4 px, noise)."""
    yy, xx = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")

    def tex(x, y, p):
        return 0.5 + 0.25 * np.sin(0.45 * x + 0.2 * y + p) + 0.15 * np.cos(0.011 * x * y + p)

    shift = 1.5 + 2.5 * yy / H
    left = np.stack([[tex(xx, yy, 1.3 * c + k) for c in range(3)] for k in range(BATCH)])
    right = np.stack([[tex(xx + shift, yy, 1.3 * c + k) for c in range(3)] for k in range(BATCH)])
    left = np.clip(left + rng.normal(0, 0.02, left.shape), 0, 1)
    right = np.clip(right + rng.normal(0, 0.02, right.shape), 0, 1)
    return left, right


def step(model, left, right, full_res=False):
    disps = model(left)
    dl = [d[:, 0:1] for d in disps]
    dr = [d[:, 1:2] for d in disps]
    total, ap, ds, lr = monodepth_loss(left, right, dl, dr, full_res=full_res)
    return disps, torch.stack([total, ap, ds, lr])


def stats(t):
    t = t.detach().double()
    return {"sum": t.sum().item(), "abs_sum": t.abs().sum().item(), "l2": t.norm().item(),
            "max_abs": t.abs().max().item()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(TORCH_THREADS)
    torch.use_deterministic_algorithms(True)
    left, right = pair(np.random.default_rng(DATA_SEED))
    # The images in float32, exactly representable in both dtypes.
    left32, right32 = torch.from_numpy(left).float(), torch.from_numpy(right).float()

    model, spec = init_model()
    m32 = copy.deepcopy(model).float()
    m32.train()
    with torch.no_grad():
        _, terms32 = step(m32, left32, right32)
    model.train()
    disps, terms = step(model, left32.double(), right32.double())
    terms[0].backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters()}
    # The same step with every scale scored at full resolution (the trainer's
    # "full_res_scales"); a train-mode forward does not read the running statistics that the
    # first one updated.
    with torch.no_grad():
        _, terms32_full = step(m32, left32, right32, full_res=True)
    model.zero_grad()
    _, terms_full = step(model, left32.double(), right32.double(), full_res=True)
    terms_full[0].backward()
    grads_full = {n: p.grad.detach().clone() for n, p in model.named_parameters()}
    # And with ELU in the decoder (the trainer's "decoder_elu"), the default loss.
    global DECODER_ELU
    DECODER_ELU = True
    with torch.no_grad():
        _, terms32_elu = step(m32, left32, right32)
    model.zero_grad()
    _, terms_elu = step(model, left32.double(), right32.double())
    terms_elu[0].backward()
    grads_elu = {n: p.grad.detach().clone() for n, p in model.named_parameters()}
    DECODER_ELU = False

    tensors = {"left": left32, "right": right32}
    # Scales 1/2 to 1/8 in full; the full-resolution map (128 KiB) by its statistics.
    for i, d in enumerate(disps[1:], start=1):
        tensors[f"disp.{i}"] = d.detach()
    for n in SELECTED:
        tensors[f"grad.{n}"] = grads[n]
        tensors[f"full_res.grad.{n}"] = grads_full[n]
        tensors[f"elu.grad.{n}"] = grads_elu[n]
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    path = args.out / "step.safetensors"
    safetensors.torch.save_file({k: v.contiguous() for k, v in sorted(tensors.items())}, str(path))
    path.chmod(0o644)
    names = ["total", "appearance", "smoothness", "left_right"]
    manifest = {
        "script": "scripts/reference/export_stereo_step.py",
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
        },
        "platform": platform.platform(),
        "torch_threads": TORCH_THREADS,
        "seeds": {"data": DATA_SEED, "init": INIT_SEED},
        "model": {"encoder": "resnet18", "width_scale": WIDTH_SCALE, "decoder_widths": WIDTHS,
                  "max_disp": MAX_DISP, "scales": SCALES},
        "batch": [BATCH, 3, H, W],
        "warp_padding": PADDING,
        "init": {"seed": INIT_SEED, "hash": "export_unet_fixtures.hash_uniform / init_rule",
                 "buffers": "PyTorch defaults (running mean 0, variance 1)"},
        "init_spec": spec,
        "loss_f64": dict(zip(names, terms.detach().tolist())),
        "loss_f32": dict(zip(names, terms32.tolist())),
        "disp0_stats": stats(disps[0]),
        "selected": SELECTED,
        "grad_stats": {n: stats(g) for n, g in grads.items()},
        "full_res": {
            "loss_f64": dict(zip(names, terms_full.detach().tolist())),
            "loss_f32": dict(zip(names, terms32_full.tolist())),
            "grad_stats": {n: stats(g) for n, g in grads_full.items()},
        },
        "elu": {
            "loss_f64": dict(zip(names, terms_elu.detach().tolist())),
            "loss_f32": dict(zip(names, terms32_elu.tolist())),
            "grad_stats": {n: stats(g) for n, g in grads_elu.items()},
        },
        "files_sha256": {path.name: hashlib.sha256(path.read_bytes()).hexdigest()},
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(json.dumps({"loss_f64": manifest["loss_f64"], "loss_f32": manifest["loss_f32"]}, indent=2))


if __name__ == "__main__":
    main()
