#!/usr/bin/env python3
"""Export Depth Anything V2 reference fixtures from transformers' `depth-estimation` pipeline.

Writes `crates/depthkit/tests/fixtures/depth_anything/` (see scripts/reference/README.md for the
layout). Everything is deterministic: fixed seeds, one torch thread, and the checks below are
assertions, so a run either reproduces the committed fixtures or fails loudly.

What it does:
1. builds three tiny random-weight `DepthAnythingForDepthEstimation` models (relative, metric,
   and a smaller "micro" relative one) with the real V2 geometry (DINOv2, patch 14, 37x37+1
   position table), saves them in the -hf layout (`save_pretrained`, legacy attention names on
   disk) with the real V2 `preprocessor_config.json`; also the micro weights with the
   transformers-5 in-memory names and in the original Depth-Anything-V2 layout (`.safetensors`
   and `.pth`);
2. creates synthetic test images (PNG/JPEG, modes RGB/L/RGBA/P, one with EXIF orientation 6);
3. runs the real pipeline on each image and records preprocessing (as sha256 hashes), raw model
   output and post-processed depth (as samples with whole-output statistics) and the 8-bit depth
   image;
4. runs the models on computed inputs (`input_pattern`; batch 2, square, non-square);
5. records the processor's output size for many input sizes (`size_rule.json`);
6. writes `manifest.json` (versions, seeds, configs, every case with shapes and value ranges).

Usage: /work/pyref/bin/python scripts/reference/export_depth_anything.py [--out DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import shutil
import sys
from pathlib import Path

import numpy as np
import PIL
import safetensors
import safetensors.torch
import torch
import torchvision
import transformers
from PIL import Image
from transformers import (
    AutoImageProcessor,
    DepthAnythingConfig,
    DepthAnythingForDepthEstimation,
    Dinov2Config,
    pipeline,
)
from transformers.image_utils import load_image
from transformers.models.dpt.image_processing_dpt import get_resize_output_image_size

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/depthkit/tests/fixtures/depth_anything"

# Seeds. Each consumer gets its own generator so that adding a case does not shift the others.
SEED_WEIGHTS = {"tiny-relative": 20240601, "tiny-metric": 20240602, "micro-relative": 20240603}
SEED_IMAGES = 7
SEED_FORWARD = 1234
SEED_SIZE_RULE = 99
TORCH_THREADS = 1

# The real V2 -hf preprocessor config (docs/reference/depth-anything-v2.md §2.3), identical for every V2 repo.
PREPROCESSOR_CONFIG = {
    "do_normalize": True,
    "do_pad": False,
    "do_rescale": True,
    "do_resize": True,
    "ensure_multiple_of": 14,
    "image_mean": [0.485, 0.456, 0.406],
    "image_processor_type": "DPTImageProcessor",
    "image_std": [0.229, 0.224, 0.225],
    "keep_aspect_ratio": True,
    "resample": 3,
    "rescale_factor": 0.00392156862745098,
    "size": {"height": 518, "width": 518},
    "size_divisor": None,
}

# Tiny model geometry. Both use the real V2 embedding geometry (patch 14, image 518).
TINY = {
    "tiny-relative": dict(layers=4, out_indices=[1, 2, 3, 4], metric=False),
    "tiny-metric": dict(layers=6, out_indices=[2, 3, 5, 6], metric=True, max_depth=20),
    # The checkpoint-layout model: its weights are also written with the transformers-5 names and
    # in the original layout, so it is small (about 0.2 MB a file); same real V2 embedding geometry.
    "micro-relative": dict(
        layers=4, out_indices=[1, 2, 3, 4], metric=False, hidden=12, neck=[4, 6, 8, 12], fusion=8, head_hidden=4
    ),
}
# The model whose weights are written in the other checkpoint layouts.
LAYOUT_MODEL = "micro-relative"
HIDDEN, HEADS, MLP_RATIO = 48, 3, 4
NECK = [16, 24, 32, 48]
FUSION, HEAD_HIDDEN = 32, 16

# Target statistics of the head's last conv (pre-activation) used to calibrate head.conv3.
# Relative: mostly positive with a few ReLU-clipped pixels; metric: sigmoid well inside (0, 1).
HEAD_TARGET = {"tiny-relative": (2.5, 1.0), "tiny-metric": (0.0, 0.8), "micro-relative": (2.5, 1.0)}

# Images: (file name, width, height) as PIL reports the *oriented* image; see make_images().
IMAGES = [
    "rgb_640x480.png",
    "rgb_800x600.jpg",
    "gray_300x200.png",
    "rgba_333x250.png",
    "palette_256x192.png",
    "exif_rot6_240x320.jpg",
    "exact_700x518.png",
    "portrait_300x450.png",
]
# The metric model runs on these only (size budget); the relative model runs on all.
METRIC_IMAGES = ["gray_300x200.png", "palette_256x192.png", "exif_rot6_240x320.jpg"]

# Model-only cases: name -> pixel_values shape. The metric model runs on the first only.
FORWARD_CASES = {
    "forward_b2_364x518": [2, 3, 364, 518],
    "forward_518x518": [1, 3, 518, 518],
    "forward_532x518": [1, 3, 532, 518],
}
METRIC_FORWARD_CASES = ["forward_b2_364x518"]
MICRO_FORWARD_CASES = ["forward_532x518"]

SIZE_RULE_FIXED = [
    (1024, 768), (640, 480), (1920, 1080), (320, 240), (4032, 3024), (3024, 4032), (700, 518),
    (1022, 1036), (1036, 1078), (14, 14), (100, 7000), (2000, 100), (10000, 100), (1, 1),
    (517, 519), (800, 600), (300, 200), (333, 250), (256, 192), (240, 320), (300, 450), (518, 518),
    (518, 1), (1, 518), (36, 10000), (37, 10000), (10000, 36), (10000, 37), (10000, 135), (10000, 136),
    (135, 10000), (136, 10000), (7, 7), (21, 21),
]


# --------------------------------------------------------------------------------------------
# small helpers


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def stats(a: np.ndarray) -> dict:
    a = np.asarray(a, dtype=np.float64)
    return {
        "min": float(a.min()),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "std": float(a.std()),
        "p01": float(np.percentile(a, 1)),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
    }


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# Model outputs are not stored whole. A sample of them is: SAMPLE_ROWS and SAMPLE_COLS (full rows
# and columns, the borders included) plus every SAMPLE_STRIDE-th row and column's crossings. The
# stride is coprime with the patch size 14, so the grid meets every position within a patch.
SAMPLE_STRIDE = 5


def sample_lines(n: int) -> list[int]:
    """The full rows (or columns) of a side of length n: both borders, their neighbours, the middle."""
    return sorted({0, 1, n // 2, n - 2, n - 1} & set(range(n)))


def sample_mask(h: int, w: int) -> np.ndarray:
    """[h, w] bool: the positions whose values are stored (tests/common computes the same)."""
    mask = np.zeros((h, w), dtype=bool)
    mask[sample_lines(h), :] = True
    mask[:, sample_lines(w)] = True
    mask[::SAMPLE_STRIDE, ::SAMPLE_STRIDE] = True
    return mask


def save_sample(path: Path, array: np.ndarray) -> dict:
    """Save the sampled values of a [..., h, w] float32 array (leading indices outermost, then
    row-major over the mask) and return its manifest entry: the whole array's shape and
    statistics, and how the sample was taken."""
    array = np.ascontiguousarray(array)
    assert array.dtype == np.float32 and array.ndim >= 2
    h, w = array.shape[-2:]
    mask = sample_mask(h, w)
    values = array.reshape(-1, h, w)[:, mask].reshape(-1)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, values, allow_pickle=False)
    assert np.array_equal(np.load(path), values)
    return {
        "shape": list(array.shape),
        "dtype": array.dtype.str,
        **stats(array),
        "abs_max": float(np.abs(array).max()),
        "sample": {
            "file": path.name,
            "rows": sample_lines(h),
            "cols": sample_lines(w),
            "stride": SAMPLE_STRIDE,
            "count": int(values.size),
        },
    }


def mix32(x: np.ndarray) -> np.ndarray:
    """An integer hash of uint32 values (xor-shift / multiply rounds), wrapping like u32 in Rust."""
    x = np.asarray(x, dtype=np.uint32).copy()
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return x


def input_pattern(shape: list[int], seed: int) -> np.ndarray:
    """Model-only inputs, computed, not stored: element i (row-major) is (b0+b1+b2+b3 - 510) / 128
    with b0..b3 the bytes of mix32(i ^ mix32(seed)). A sum of four uniform bytes, so close to a
    normal distribution (mean 0, std 1.155, within +-3.99); every value is exact in f16 and f32.
    `tests/common` computes the same values; the manifest holds the sha256 of their f32 bytes."""
    n = int(np.prod(shape))
    key = mix32(np.array([seed], dtype=np.uint32))[0]
    h = mix32(np.arange(n, dtype=np.uint32) ^ key)
    s = (h & 0xFF) + ((h >> 8) & 0xFF) + ((h >> 16) & 0xFF) + (h >> 24)
    x = ((s.astype(np.int32) - 510).astype(np.float32) / np.float32(128)).reshape(shape)
    assert np.array_equal(x.astype(np.float16).astype(np.float32), x)
    return x


def save_npy(path: Path, array: np.ndarray) -> dict:
    """Save a C-ordered little-endian array and return its manifest entry."""
    path.parent.mkdir(parents=True, exist_ok=True)
    array = np.ascontiguousarray(array)
    np.save(path, array, allow_pickle=False)
    return {"shape": list(array.shape), "dtype": array.dtype.str, **stats(array)}


# --------------------------------------------------------------------------------------------
# 1. models


def tiny_config(name: str) -> DepthAnythingConfig:
    spec = TINY[name]
    hidden = spec.get("hidden", HIDDEN)
    backbone = Dinov2Config(
        hidden_size=hidden,
        num_hidden_layers=spec["layers"],
        num_attention_heads=HEADS,
        mlp_ratio=MLP_RATIO,
        image_size=518,
        patch_size=14,
        out_indices=spec["out_indices"],
        reshape_hidden_states=False,
        apply_layernorm=True,
    )
    kwargs = dict(
        backbone_config=backbone,
        reassemble_hidden_size=hidden,
        neck_hidden_sizes=spec.get("neck", NECK),
        fusion_hidden_size=spec.get("fusion", FUSION),
        head_hidden_size=spec.get("head_hidden", HEAD_HIDDEN),
    )
    if spec["metric"]:
        kwargs.update(depth_estimation_type="metric", max_depth=spec["max_depth"])
    return DepthAnythingConfig(**kwargs)


def sparse_relative_config_json() -> dict:
    """config.json for tiny-relative in the sparse style of the real V2-Small-hf file.

    The real file was written as a diff against the defaults of the time: no
    `depth_estimation_type`, no `max_depth`, and a backbone_config with only a few keys
    (docs/reference/depth-anything-v2.md §2.2). The Rust loader must apply the same defaults.
    """
    spec = TINY["tiny-relative"]
    return {
        "_commit_hash": None,
        "architectures": ["DepthAnythingForDepthEstimation"],
        "backbone": None,
        "backbone_config": {
            "architectures": ["Dinov2Model"],
            "hidden_size": HIDDEN,
            "image_size": 518,
            "model_type": "dinov2",
            "num_attention_heads": HEADS,
            "num_hidden_layers": spec["layers"],
            "out_features": [f"stage{i}" for i in spec["out_indices"]],
            "out_indices": spec["out_indices"],
            "patch_size": 14,
            "reshape_hidden_states": False,
            "torch_dtype": "float32",
        },
        "backbone_kwargs": None,
        "fusion_hidden_size": FUSION,
        "head_hidden_size": HEAD_HIDDEN,
        "head_in_index": -1,
        "initializer_range": 0.02,
        "model_type": "depth_anything",
        "neck_hidden_sizes": NECK,
        "patch_size": 14,
        "reassemble_factors": [4, 2, 1, 0.5],
        "reassemble_hidden_size": HIDDEN,
        "torch_dtype": "float32",
        "transformers_version": "4.40.0.dev0",
        "use_pretrained_backbone": False,
    }


def randomize(model: DepthAnythingForDepthEstimation, seed: int) -> None:
    """Give every tensor a non-trivial seeded random value (in parameter order)."""
    g = torch.Generator().manual_seed(seed)

    def normal(shape, std=1.0, mean=0.0):
        return torch.randn(shape, generator=g) * std + mean

    with torch.no_grad():
        for name, p in model.named_parameters():
            shape = p.shape
            leaf = name.rsplit(".", 1)[-1]
            if "layer_scale" in name:
                v = torch.rand(shape, generator=g) * 0.8 + 0.2  # U(0.2, 1.0)
            elif ("norm" in name) and leaf == "weight":  # norm1, norm2, layernorm
                v = normal(shape, 0.2, 1.0)
            elif ("norm" in name) and leaf == "bias":
                v = normal(shape, 0.1)
            elif name.endswith("cls_token") or name.endswith("mask_token"):
                v = normal(shape, 1.0)
            elif name.endswith("position_embeddings"):
                v = normal(shape, 0.7)
            elif leaf == "bias":
                v = normal(shape, 0.1)
            elif leaf == "weight" and p.dim() == 2:  # Linear [out, in]
                v = normal(shape, 1.0 / math.sqrt(shape[1]))
            elif leaf == "weight" and p.dim() == 4:
                if name.startswith("neck.reassemble_stage.layers.") and name.endswith("resize.weight") and (
                    ".0." in name or ".1." in name
                ):
                    # ConvTranspose2d [in, out, k, k] with stride == k: each output sees `in` taps.
                    fan_in = shape[0]
                else:
                    fan_in = shape[1] * shape[2] * shape[3]
                gain = math.sqrt(2.0) if ("residual_layer" in name or name.startswith("head.")) else 1.0
                v = normal(shape, gain / math.sqrt(fan_in))
            else:
                raise RuntimeError(f"no init rule for {name} {tuple(shape)}")
            p.copy_(v.to(p.dtype))
        # There are no buffers that carry state (no BatchNorm); make sure of it.
        assert not any(True for _ in model.named_buffers()), list(model.named_buffers())


def calibrate_head(model, target: tuple[float, float], inputs: list[torch.Tensor]) -> dict:
    """Rescale head.conv3 so that its pre-activation has the target (mean, std) over `inputs`."""
    captured = []
    h = model.head.conv3.register_forward_hook(lambda m, i, o: captured.append(o.detach().flatten()))
    with torch.inference_mode():
        for x in inputs:
            model(pixel_values=x)
    h.remove()
    z = torch.cat(captured)
    mean, std = float(z.mean()), float(z.std())
    target_mean, target_std = target
    scale = target_std / std
    with torch.no_grad():
        conv3 = model.head.conv3
        conv3.weight.mul_(scale)
        conv3.bias.copy_((conv3.bias - mean) * scale + target_mean)
    return {"pre_mean": mean, "pre_std": std, "scale": scale, "target": [target_mean, target_std]}


def activation_report(model, x: torch.Tensor) -> dict:
    """Std of the main intermediate activations, to show nothing vanishes or explodes."""
    report = {}
    hooks = []

    def add(mod, key):
        def hook(m, i, o):
            t = o[0] if isinstance(o, (tuple, list)) else o
            if hasattr(t, "predicted_depth"):
                t = t.predicted_depth
            report[key] = round(float(t.float().std()), 4)

        hooks.append(mod.register_forward_hook(hook))

    add(model.backbone.embeddings, "embeddings")
    for i, layer in enumerate(model.backbone.encoder.layer):
        add(layer, f"encoder.layer.{i}")
    for j, layer in enumerate(model.neck.reassemble_stage.layers):
        add(layer, f"reassemble.{j}")
    for k, layer in enumerate(model.neck.fusion_stage.layers):
        add(layer, f"fusion.{k}")
    add(model.head.conv1, "head.conv1")
    add(model.head.conv2, "head.conv2")
    add(model.head.conv3, "head.conv3")
    with torch.inference_mode():
        model(pixel_values=x)
    for h in hooks:
        h.remove()
    return report


# Original Depth-Anything-V2 layout (docs/reference/depth-anything-v2.md §7.3), as a map from original to -hf names.
def hf_to_original(sd: dict[str, torch.Tensor], num_layers: int) -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}
    used = set()

    def take(hf_key):
        used.add(hf_key)
        return sd[hf_key].clone().contiguous()

    e = "backbone.embeddings."
    out["pretrained.cls_token"] = take(e + "cls_token")
    out["pretrained.mask_token"] = take(e + "mask_token")
    out["pretrained.pos_embed"] = take(e + "position_embeddings")
    for s in ("weight", "bias"):
        out[f"pretrained.patch_embed.proj.{s}"] = take(e + f"patch_embeddings.projection.{s}")
    for i in range(num_layers):
        hf = f"backbone.encoder.layer.{i}."
        orig = f"pretrained.blocks.{i}."
        for s in ("weight", "bias"):
            out[orig + f"norm1.{s}"] = take(hf + f"norm1.{s}")
            out[orig + f"norm2.{s}"] = take(hf + f"norm2.{s}")
            out[orig + f"attn.qkv.{s}"] = torch.cat(
                [take(hf + f"attention.{p}_proj.{s}") for p in ("q", "k", "v")], dim=0
            ).contiguous()
            out[orig + f"attn.proj.{s}"] = take(hf + f"attention.o_proj.{s}")
            out[orig + f"mlp.fc1.{s}"] = take(hf + f"mlp.fc1.{s}")
            out[orig + f"mlp.fc2.{s}"] = take(hf + f"mlp.fc2.{s}")
        out[orig + "ls1.gamma"] = take(hf + "layer_scale1.lambda1")
        out[orig + "ls2.gamma"] = take(hf + "layer_scale2.lambda1")
    for s in ("weight", "bias"):
        out[f"pretrained.norm.{s}"] = take(f"backbone.layernorm.{s}")
    for j in range(4):
        for s in ("weight", "bias"):
            out[f"depth_head.projects.{j}.{s}"] = take(f"neck.reassemble_stage.layers.{j}.projection.{s}")
            if j != 2:
                out[f"depth_head.resize_layers.{j}.{s}"] = take(f"neck.reassemble_stage.layers.{j}.resize.{s}")
        out[f"depth_head.scratch.layer{j + 1}_rn.weight"] = take(f"neck.convs.{j}.weight")
    for n in range(1, 5):
        hf = f"neck.fusion_stage.layers.{4 - n}."
        orig = f"depth_head.scratch.refinenet{n}."
        for s in ("weight", "bias"):
            out[orig + f"out_conv.{s}"] = take(hf + f"projection.{s}")
            for r in (1, 2):
                for c in (1, 2):
                    out[orig + f"resConfUnit{r}.conv{c}.{s}"] = take(hf + f"residual_layer{r}.convolution{c}.{s}")
    for s in ("weight", "bias"):
        out[f"depth_head.scratch.output_conv1.{s}"] = take(f"head.conv1.{s}")
        out[f"depth_head.scratch.output_conv2.0.{s}"] = take(f"head.conv2.{s}")
        out[f"depth_head.scratch.output_conv2.2.{s}"] = take(f"head.conv3.{s}")
    missing = set(sd) - used
    assert not missing, f"hf tensors not mapped to the original layout: {sorted(missing)}"
    return out


def original_to_hf(orig: dict[str, torch.Tensor], legacy: bool) -> dict[str, torch.Tensor]:
    """Spec section 2.3, forward direction (independent of hf_to_original: parses key by key)."""
    out: dict[str, torch.Tensor] = {}
    attn = (
        {"q": "attention.attention.query", "k": "attention.attention.key", "v": "attention.attention.value",
         "o": "attention.output.dense"}
        if legacy
        else {"q": "attention.q_proj", "k": "attention.k_proj", "v": "attention.v_proj", "o": "attention.o_proj"}
    )
    simple = {
        "pretrained.cls_token": "backbone.embeddings.cls_token",
        "pretrained.mask_token": "backbone.embeddings.mask_token",
        "pretrained.pos_embed": "backbone.embeddings.position_embeddings",
        "pretrained.patch_embed.proj.weight": "backbone.embeddings.patch_embeddings.projection.weight",
        "pretrained.patch_embed.proj.bias": "backbone.embeddings.patch_embeddings.projection.bias",
        "pretrained.norm.weight": "backbone.layernorm.weight",
        "pretrained.norm.bias": "backbone.layernorm.bias",
        "depth_head.scratch.output_conv1.weight": "head.conv1.weight",
        "depth_head.scratch.output_conv1.bias": "head.conv1.bias",
        "depth_head.scratch.output_conv2.0.weight": "head.conv2.weight",
        "depth_head.scratch.output_conv2.0.bias": "head.conv2.bias",
        "depth_head.scratch.output_conv2.2.weight": "head.conv3.weight",
        "depth_head.scratch.output_conv2.2.bias": "head.conv3.bias",
    }
    for key, t in orig.items():
        parts = key.split(".")
        if key in simple:
            out[simple[key]] = t
        elif key.startswith("pretrained.blocks."):
            i, rest = parts[2], ".".join(parts[3:])
            hf = f"backbone.encoder.layer.{i}."
            if rest.startswith("attn.qkv."):
                d = t.shape[0] // 3
                for n, p in enumerate(("q", "k", "v")):
                    out[hf + attn[p] + "." + parts[-1]] = t[n * d:(n + 1) * d]
            elif rest.startswith("attn.proj."):
                out[hf + attn["o"] + "." + parts[-1]] = t
            elif rest == "ls1.gamma":
                out[hf + "layer_scale1.lambda1"] = t
            elif rest == "ls2.gamma":
                out[hf + "layer_scale2.lambda1"] = t
            else:  # norm1, norm2, mlp.fc1, mlp.fc2
                out[hf + rest] = t
        elif key.startswith("depth_head.projects."):
            out[f"neck.reassemble_stage.layers.{parts[2]}.projection.{parts[3]}"] = t
        elif key.startswith("depth_head.resize_layers."):
            out[f"neck.reassemble_stage.layers.{parts[2]}.resize.{parts[3]}"] = t
        elif key.startswith("depth_head.scratch.layer") and "_rn" in key:
            j = int(parts[2][len("layer"):-len("_rn")]) - 1
            out[f"neck.convs.{j}.{parts[3]}"] = t
        elif key.startswith("depth_head.scratch.refinenet"):
            k = 4 - int(parts[2][len("refinenet"):])
            hf = f"neck.fusion_stage.layers.{k}."
            if parts[3] == "out_conv":
                out[hf + "projection." + parts[4]] = t
            else:  # resConfUnitR.convC.s
                r, c = parts[3][-1], parts[4][-1]
                out[hf + f"residual_layer{r}.convolution{c}.{parts[5]}"] = t
        else:
            raise KeyError(key)
    return out


def build_models(out: Path, log: list) -> dict:
    info = {}
    if (out / "models").exists():
        shutil.rmtree(out / "models")  # everything in it is written below
    calib_gen = torch.Generator().manual_seed(SEED_FORWARD + 1)
    calib_x = torch.randn(1, 3, 518, 686, generator=calib_gen)
    # A smooth, larger-amplitude variant stands in for natural images.
    calib_smooth = torch.nn.functional.avg_pool2d(calib_x, 15, stride=1, padding=7) * 3.0
    for name in TINY:
        torch.manual_seed(SEED_WEIGHTS[name])
        cfg = tiny_config(name)
        model = DepthAnythingForDepthEstimation(cfg).eval()
        randomize(model, SEED_WEIGHTS[name])
        calib = calibrate_head(model, HEAD_TARGET[name], [calib_x, calib_smooth])
        act = activation_report(model, calib_x)
        d = out / "models" / name
        if d.exists():
            shutil.rmtree(d)
        model.save_pretrained(d)
        if name == "tiny-relative":
            (d / "config.json").write_text(json.dumps(sparse_relative_config_json(), indent=2) + "\n")
        (d / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR_CONFIG, indent=2) + "\n")
        # Reload and check that the saved directory is the same model.
        again = DepthAnythingForDepthEstimation.from_pretrained(d).eval()
        sd0, sd1 = model.state_dict(), again.state_dict()
        assert sd0.keys() == sd1.keys() and all(torch.equal(sd0[k], sd1[k]) for k in sd0)
        assert again.config.to_dict()["backbone_config"]["out_indices"] == TINY[name]["out_indices"]
        assert again.config.depth_estimation_type == ("metric" if TINY[name]["metric"] else "relative")
        with safetensors.safe_open(str(d / "model.safetensors"), "pt") as f:
            disk_keys = sorted(f.keys())
        assert any(k.endswith("attention.attention.query.weight") for k in disk_keys)
        assert any(k.endswith("attention.output.dense.weight") for k in disk_keys)
        assert not any("q_proj" in k for k in disk_keys)
        info[name] = {
            "dir": f"models/{name}",
            "seed": SEED_WEIGHTS[name],
            "config": json.loads((d / "config.json").read_text()),
            "config_style": "sparse, like the real V2-Small-hf config.json (no depth_estimation_type / max_depth)"
            if name == "tiny-relative"
            else "full, as transformers 5.27.1 save_pretrained writes it",
            "num_tensors": len(disk_keys),
            "num_params": int(sum(p.numel() for p in model.parameters())),
            "head_calibration": calib,
            "activation_std": act,
            "weights_sha256": sha256(d / "model.safetensors"),
        }
        log.append(f"[{name}] {len(disk_keys)} tensors, {info[name]['num_params']} params, calib {calib}")
        log.append(f"[{name}] activation std: {act}")

        if name == LAYOUT_MODEL:
            info.update(write_alternative_layouts(out, d, model, cfg, name))
    return info


def write_alternative_layouts(out: Path, d: Path, model, cfg, name: str) -> dict:
    info = {}
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    assert any(k.endswith("attention.q_proj.weight") for k in sd), "expected transformers-5 in-memory names"
    # -hf layout with the transformers-5 in-memory names.
    nd = out / "models" / f"{name}-newnames"
    if nd.exists():
        shutil.rmtree(nd)
    nd.mkdir(parents=True)
    safetensors.torch.save_file(sd, str(nd / "model.safetensors"), metadata={"format": "pt"})
    shutil.copy(d / "config.json", nd / "config.json")
    shutil.copy(d / "preprocessor_config.json", nd / "preprocessor_config.json")
    again = DepthAnythingForDepthEstimation.from_pretrained(nd).eval()
    assert all(torch.equal(again.state_dict()[k], sd[k]) for k in sd)
    info[f"{name}-newnames"] = {
        "dir": f"models/{name}-newnames",
        "same_weights_as": name,
        "note": "attention tensors named attention.{q,k,v,o}_proj (transformers 5 in memory)",
        "weights_sha256": sha256(nd / "model.safetensors"),
    }
    # Original Depth-Anything-V2 layout.
    legacy = safetensors.torch.load_file(str(d / "model.safetensors"))
    orig = hf_to_original(sd, cfg.backbone_config.num_hidden_layers)
    back_new = original_to_hf(orig, legacy=False)
    back_legacy = original_to_hf(orig, legacy=True)
    assert back_new.keys() == sd.keys(), set(back_new) ^ set(sd)
    assert all(torch.equal(back_new[k], sd[k]) for k in sd)
    assert back_legacy.keys() == legacy.keys(), set(back_legacy) ^ set(legacy)
    assert all(torch.equal(back_legacy[k], legacy[k]) for k in legacy)
    od = out / "original"
    if od.exists():
        shutil.rmtree(od)
    od.mkdir(parents=True)
    safetensors.torch.save_file(orig, str(od / f"{name}.safetensors"), metadata={"format": "pt"})
    torch.save(orig, od / f"{name}.pth")
    reloaded = torch.load(od / f"{name}.pth", map_location="cpu", weights_only=True)
    assert reloaded.keys() == orig.keys() and all(torch.equal(reloaded[k], orig[k]) for k in orig)
    info[f"original/{name}"] = {
        "files": [f"original/{name}.safetensors", f"original/{name}.pth"],
        "same_weights_as": name,
        "num_tensors": len(orig),
        "note": "Depth-Anything-V2 layout: pretrained.*, fused attn.qkv (q,k,v rows), depth_head.*, "
        "refinenet{n} = fusion_stage.layers.{4-n}; verified to map back to the -hf state dict exactly",
        "safetensors_sha256": sha256(od / f"{name}.safetensors"),
    }
    return info


# --------------------------------------------------------------------------------------------
# 2. images


def scene(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A natural-looking RGB uint8 scene [h, w, 3]: gradients, shapes, texture, noise, clipping."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = x / max(w - 1, 1), y / max(h - 1, 1)
    horizon = 0.45 + 0.1 * np.sin(2 * np.pi * (u * 1.3 + rng.uniform()))
    sky = np.stack([90 + 80 * v, 140 + 70 * v, 230 - 40 * v], -1)
    ground = np.stack([120 - 60 * (v - horizon), 100 + 30 * u, 60 + 20 * np.sin(9 * u)], -1)
    img = np.where((v < horizon)[..., None], sky, ground)
    # Low-frequency illumination.
    for _ in range(3):
        fx, fy, ph = rng.uniform(0.5, 3), rng.uniform(0.5, 3), rng.uniform(0, 2 * np.pi)
        img += rng.uniform(8, 20) * np.sin(2 * np.pi * (fx * u + fy * v) + ph)[..., None]
    # Shaded discs (radial gradients) and hard-edged rectangles with stripes.
    for _ in range(5):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.2) * min(w, h) + 2
        dist = np.hypot(x - cx, y - cy) / r
        color = rng.uniform(0, 255, 3)
        shade = np.clip(1.2 - 0.6 * dist, 0, 1)[..., None]
        img = np.where((dist < 1)[..., None], color * shade + 30 * (1 - shade), img)
    for _ in range(3):
        x0, y0 = rng.uniform(0, w * 0.8), rng.uniform(0, h * 0.8)
        x1, y1 = x0 + rng.uniform(0.1, 0.3) * w + 2, y0 + rng.uniform(0.1, 0.3) * h + 2
        m = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        period = rng.uniform(2.2, 6.0)
        stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (x + 0.5 * y) / period))
        color = rng.uniform(0, 255, 3)
        img = np.where(m[..., None], color * (0.4 + 0.6 * stripes[..., None]), img)
    # Saturated black and white blocks so that resampling overshoot is clamped.
    bw, bh = max(w // 10, 1), max(h // 10, 1)
    img[:bh, :bw] = 255.0
    img[-bh:, -bw:] = 0.0
    img[:bh, -bw:][::2, ::2] = 0.0  # a fine checker, at the Nyquist limit
    img[:bh, -bw:][1::2, 1::2] = 255.0
    # Fine texture and noise.
    img += 10 * np.sin(2 * np.pi * x / 3.1)[..., None] * np.sin(2 * np.pi * y / 4.7)[..., None]
    img += rng.normal(0, 6, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def make_images(img_dir: Path) -> dict:
    """Create the test images. Returns per-image metadata."""
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    rng = np.random.default_rng(SEED_IMAGES)
    meta = {}

    def rgb(w, h):
        return Image.fromarray(scene(w, h, rng), "RGB")

    rgb(640, 480).save(img_dir / "rgb_640x480.png", optimize=False)
    meta["rgb_640x480.png"] = {"note": "RGB PNG; upscale in preprocessing, downscale in post-processing"}
    rgb(800, 600).save(img_dir / "rgb_800x600.jpg", quality=92)
    meta["rgb_800x600.jpg"] = {"note": "RGB JPEG quality 92, 4:2:0; antialiased downscale in preprocessing"}
    g = scene(300, 200, rng).astype(np.float64)
    gray = np.clip(np.round(0.3 * g[..., 0] + 0.55 * g[..., 1] + 0.15 * g[..., 2]), 0, 255).astype(np.uint8)
    Image.fromarray(gray, "L").save(img_dir / "gray_300x200.png")
    meta["gray_300x200.png"] = {"note": "mode L; replicated to RGB"}
    base = scene(333, 250, rng)
    yy, xx = np.mgrid[0:250, 0:333]
    alpha = np.clip(255 * xx / 332.0 * (0.5 + 0.5 * np.cos(yy / 20.0)), 0, 255)
    alpha[np.hypot(xx - 100, yy - 120) < 50] = 0  # fully transparent disc: RGB under it still counts
    rgba = np.dstack([base, np.round(alpha).astype(np.uint8)])
    Image.fromarray(rgba, "RGBA").save(img_dir / "rgba_333x250.png")
    meta["rgba_333x250.png"] = {"note": "RGBA with varying alpha; alpha is dropped, not composited"}
    pal = rgb(256, 192).quantize(colors=200, method=Image.Quantize.MEDIANCUT)
    assert pal.mode == "P"
    pal.save(img_dir / "palette_256x192.png")
    meta["palette_256x192.png"] = {"note": "mode P (200-colour palette, Floyd-Steinberg dithered)"}
    stored = rgb(320, 240)  # stored pixels 320 wide, 240 tall
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 degrees clockwise to display
    stored.save(img_dir / "exif_rot6_240x320.jpg", quality=95, subsampling=0, exif=exif.tobytes())
    meta["exif_rot6_240x320.jpg"] = {
        "note": "JPEG quality 95, 4:4:4, stored 320x240, EXIF Orientation=6 -> oriented 240x320"
    }
    rgb(700, 518).save(img_dir / "exact_700x518.png")
    meta["exact_700x518.png"] = {"note": "already 518 high and a multiple of 14 wide: no resampling"}
    rgb(300, 450).save(img_dir / "portrait_300x450.png")
    meta["portrait_300x450.png"] = {"note": "portrait RGB"}
    for name in IMAGES:
        raw = Image.open(img_dir / name)
        meta[name].update(
            {
                "file_mode": raw.mode,
                "stored_size_wh": list(raw.size),
                "oriented_size_wh": list(load_image(str(img_dir / name)).size),
                "sha256": sha256(img_dir / name),
            }
        )
    return meta


# --------------------------------------------------------------------------------------------
# 3. pipeline cases


def probes(hwc: np.ndarray) -> dict:
    """A few pixels of an H x W x 3 uint8 image, to tell where a hash mismatch comes from."""
    h, w = hwc.shape[:2]
    at = {"0,0": (0, 0), "0,last": (0, w - 1), "mid": (h // 2, w // 2), "last,0": (h - 1, 0), "last": (h - 1, w - 1)}
    out = {k: [int(y), int(x), *map(int, hwc[y, x])] for k, (y, x) in at.items()}
    out["row0"] = hwc[0, : min(w, 16)].astype(int).tolist()
    return out


MEAN_255 = (torch.tensor(PREPROCESSOR_CONFIG["image_mean"], dtype=torch.float32) * 255).view(1, 3, 1, 1)
STD_255 = (torch.tensor(PREPROCESSOR_CONFIG["image_std"], dtype=torch.float32) * 255).view(1, 3, 1, 1)


def normalize_u8(u8: torch.Tensor) -> torch.Tensor:
    """Spec section 4.4: (f32(u8) - f32(mean)*255) / (f32(std)*255), true division in f32."""
    return (u8.to(torch.float32) - MEAN_255) / STD_255


def recover_u8(pv: torch.Tensor) -> torch.Tensor:
    """The resized uint8 image behind pixel_values; asserted to re-normalize bit-exactly."""
    u8 = torch.round(pv * STD_255 + MEAN_255).clamp(0, 255).to(torch.uint8)
    assert torch.equal(normalize_u8(u8), pv), "pixel_values are not an exact normalization of uint8 values"
    return u8


def normalize_lut(out: Path, proc_dir: Path) -> dict:
    """pixel value for every uint8 level and channel, from the real processor.

    A 518x518 image needs no resize (the size rule maps it to itself), so the processor only
    normalizes: row 0 of channel c holds level k at column k.
    """
    proc = AutoImageProcessor.from_pretrained(str(proc_dir))
    rng = np.random.default_rng(SEED_IMAGES + 1)
    img = rng.integers(0, 256, (518, 518, 3), dtype=np.uint8)
    img[0, :256, :] = np.arange(256, dtype=np.uint8)[:, None]
    img[1, :256, :] = np.arange(255, -1, -1, dtype=np.uint8)[:, None]
    pv = proc(images=Image.fromarray(img, "RGB"), return_tensors="pt")["pixel_values"]
    assert pv.shape == (1, 3, 518, 518)
    u8 = torch.from_numpy(img).permute(2, 0, 1)[None]
    assert torch.equal(recover_u8(pv), u8), "a 518x518 image must not be resampled"
    lut = pv[0, :, 0, :256].contiguous()  # [3, 256]
    assert torch.equal(lut, normalize_u8(torch.arange(256).view(1, 1, 1, 256).expand(1, 3, 1, 256))[0, :, 0])
    entry = save_npy(out / "expected" / "preprocess" / "normalize_lut.npy", lut.numpy())
    entry["note"] = "normalize_lut[c, k] = pixel_values value of uint8 level k in channel c (R, G, B)"
    return entry


def run_pipeline_cases(out: Path, img_dir: Path, log: list) -> dict:
    cases = {}
    pre_dir = out / "expected" / "preprocess"
    if pre_dir.exists():
        shutil.rmtree(pre_dir)
    pre_dir.mkdir(parents=True)
    first_pv = {}
    for model_name, images in (("tiny-relative", IMAGES), ("tiny-metric", METRIC_IMAGES)):
        mdir = out / "models" / model_name
        pipe = pipeline("depth-estimation", model=str(mdir), device="cpu")
        proc = AutoImageProcessor.from_pretrained(str(mdir))
        assert type(proc).__name__ == type(pipe.image_processor).__name__ == "DPTImageProcessor"
        model = pipe.model
        captured = {}

        def pre_hook(m, args, kwargs):
            captured["pixel_values"] = kwargs["pixel_values"].detach().clone()

        def post_hook(m, args, kwargs, output):
            captured["raw"] = output.predicted_depth.detach().clone()

        h1 = model.register_forward_pre_hook(pre_hook, with_kwargs=True)
        h2 = model.register_forward_hook(post_hook, with_kwargs=True)
        for name in images:
            stem = Path(name).stem
            path = img_dir / name
            captured.clear()
            result = pipe(str(path))
            pv = captured["pixel_values"]
            raw = captured["raw"]
            # The same processor, called directly, gives the same pixel_values.
            image = load_image(str(path))
            pv2 = proc(images=image, return_tensors="pt")["pixel_values"]
            assert pv.dtype == torch.float32 and torch.equal(pv, pv2), f"{name}: processor mismatch"
            if stem in first_pv:
                assert torch.equal(first_pv[stem], pv), f"{name}: pixel_values differ between models"
            first_pv[stem] = pv
            # The model called directly gives the same raw output.
            with torch.inference_mode():
                raw2 = model(pixel_values=pv2).predicted_depth
            assert torch.equal(raw, raw2), f"{name}: model output not reproducible"
            # Post-processing as docs/reference/depth-anything-v2.md §5 describes it.
            H, W = image.size[1], image.size[0]
            pd = result["predicted_depth"].detach()
            pd2 = torch.nn.functional.interpolate(
                raw[0][None, None], size=(H, W), mode="bicubic", align_corners=False
            ).squeeze()
            assert pd.shape == (H, W) and torch.equal(pd, pd2), f"{name}: post-processing mismatch"
            if tuple(pv.shape[-2:]) == (H, W):  # no resampling: post-processing is an identity
                assert torch.equal(pd, raw[0]), f"{name}: same-size bicubic is not an identity"
            dn = pd.numpy()
            depth_img = Image.fromarray(((dn - dn.min()) / (dn.max() - dn.min()) * 255).astype("uint8"))
            assert result["depth"].mode == "L" and result["depth"].size == (W, H)
            assert np.array_equal(np.asarray(result["depth"]), np.asarray(depth_img))

            # Preprocessing outputs are model-independent: recorded once.
            if stem not in cases.get("preprocess", {}):
                u8 = recover_u8(pv)  # [1, 3, H, W]; asserts normalize_u8(u8) == pv bit for bit
                hwc = np.ascontiguousarray(u8[0].permute(1, 2, 0).numpy())
                pv_bytes = np.ascontiguousarray(pv.numpy()).astype("<f4").tobytes()
                pre = {
                    # Exactness is the claim, so hashes instead of the arrays: the resized uint8
                    # RGB image (H x W x 3, row-major) and pixel_values (f32 little-endian, NCHW).
                    "resized_rgb_shape": list(hwc.shape),
                    "resized_rgb_sha256": sha256_bytes(hwc.tobytes()),
                    "resized_rgb_probes": probes(hwc),
                    "pixel_values_shape": list(pv.shape),
                    "pixel_values_stats": stats(pv.numpy()),
                    "pixel_values_sha256": sha256_bytes(pv_bytes),
                }
                if name.endswith(".jpg"):
                    # Decoded + oriented RGB as PIL/libjpeg produced it, so that JPEG decoder
                    # differences can be told apart from preprocessing differences.
                    oriented = np.ascontiguousarray(np.asarray(image.convert("RGB")))
                    assert image.mode == "RGB" and oriented.dtype == np.uint8
                    pre["oriented_rgb_shape"] = list(oriented.shape)
                    pre["oriented_rgb_sha256"] = sha256_bytes(oriented.tobytes())
                    pre["oriented_rgb_probes"] = probes(oriented)
                cases.setdefault("preprocess", {})[stem] = {
                    "image": f"images/{name}",
                    "oriented_size_wh": [W, H],
                    **pre,
                }
            case_dir = out / "expected" / model_name / stem
            if case_dir.exists():
                shutil.rmtree(case_dir)
            case_dir.mkdir(parents=True)
            entry = {
                "image": f"images/{name}",
                "preprocess": f"expected/preprocess/{stem}",
                "pixel_values_shape": list(pv.shape),
                "raw_depth": save_sample(case_dir / "raw_depth.sample.npy", raw.numpy()),
                "predicted_depth": save_sample(case_dir / "predicted_depth.sample.npy", pd.numpy()),
            }
            result["depth"].save(case_dir / "depth.png")
            entry["depth_png"] = {"size_wh": [W, H], "mode": "L", **stats(np.asarray(result["depth"]))}
            raw_np = raw.numpy()
            entry["raw_positive_fraction"] = float((raw_np > 0).mean())
            cases.setdefault(model_name, {})[stem] = entry
            log.append(
                f"[{model_name}] {name}: pv {tuple(pv.shape)} raw [{raw_np.min():.4f}, {raw_np.max():.4f}] "
                f"std {raw_np.std():.4f} >0: {100 * (raw_np > 0).mean():.2f}%  pd {tuple(pd.shape)}"
            )
        h1.remove()
        h2.remove()
    return cases


# --------------------------------------------------------------------------------------------
# 4. model-only cases


def run_forward_cases(out: Path, log: list) -> dict:
    cases = {}
    inp_dir = out / "expected" / "forward_inputs"
    if inp_dir.exists():
        shutil.rmtree(inp_dir)  # inputs were stored here before they were computed
    inputs = {}
    for n, (case, shape) in enumerate(FORWARD_CASES.items()):
        seed = SEED_FORWARD + 100 * n
        x = input_pattern(shape, seed)
        inputs[case] = torch.from_numpy(x)
        cases.setdefault("forward_inputs", {})[case] = {
            "seed": seed,
            "shape": list(shape),
            "pixel_values_sha256": sha256_bytes(x.astype("<f4").tobytes()),
            "first": x.reshape(-1)[:8].tolist(),
            **stats(x),
            "formula": "x[i] = (b0+b1+b2+b3 - 510) / 128, b0..b3 = bytes of mix32(i ^ mix32(seed)), "
            "i the row-major index; mix32: x ^= x>>16; x *= 0x7feb352d; x ^= x>>15; x *= 0x846ca68b; "
            "x ^= x>>16 (u32, wrapping)",
        }
    for model_name in TINY:
        model = DepthAnythingForDepthEstimation.from_pretrained(out / "models" / model_name).eval()
        for case, x in inputs.items():
            if model_name == "tiny-metric" and case not in METRIC_FORWARD_CASES:
                continue
            if model_name == "micro-relative" and case not in MICRO_FORWARD_CASES:
                continue
            with torch.inference_mode():
                raw = model(pixel_values=x).predicted_depth
            d = out / "expected" / model_name / case
            if d.exists():
                shutil.rmtree(d)
            entry = {
                "pixel_values": f"cases.forward_inputs.{case}",
                "pixel_values_shape": list(x.shape),
                "raw_depth": save_sample(d / "raw_depth.sample.npy", raw.numpy()),
                "raw_positive_fraction": float((raw > 0).float().mean()),
            }
            cases.setdefault(model_name, {})[case] = entry
            r = raw.numpy()
            log.append(
                f"[{model_name}] {case}: raw {tuple(r.shape)} [{r.min():.4f}, {r.max():.4f}] std {r.std():.4f} "
                f">0: {100 * (r > 0).mean():.2f}%  p5/p50/p95 {np.percentile(r, [5, 50, 95]).round(3).tolist()}"
            )
    return cases


# --------------------------------------------------------------------------------------------
# 5. size rule


def size_rule(out: Path, proc_dir: Path) -> dict:
    proc = AutoImageProcessor.from_pretrained(str(proc_dir))
    rng = np.random.default_rng(SEED_SIZE_RULE)
    pairs = list(SIZE_RULE_FIXED)
    while len(pairs) < len(SIZE_RULE_FIXED) + 30:
        w = int(round(math.exp(rng.uniform(0, math.log(5000)))))
        h = int(round(math.exp(rng.uniform(0, math.log(5000)))))
        if (w, h) not in pairs:
            pairs.append((w, h))
    # Constructed ties: |1 - sw| == |1 - sh| cannot be hit exactly in floats in general; 1036x1078
    # (a tie in the *rounding*, 38.5) is in the fixed list. Add more rounding ties of that kind.
    for w, h in ((1036, 1050), (518, 539), (1036, 1106)):
        if (w, h) not in pairs:
            pairs.append((w, h))

    class Shape:
        def __init__(self, h, w):
            self.shape = (3, h, w)

    rows = []
    for w, h in pairs:
        row = {"width": w, "height": h}
        try:
            s = get_resize_output_image_size(Shape(h, w), (518, 518), True, 14)
            fn = (int(s.height), int(s.width))
        except Exception as e:  # noqa: BLE001
            fn = ("error", str(e))
        if w * h <= 4032 * 4032:
            try:
                pv = proc(images=Image.new("RGB", (w, h), (128, 64, 32)), return_tensors="pt")["pixel_values"]
                row["height_out"], row["width_out"] = int(pv.shape[2]), int(pv.shape[3])
                assert fn == (row["height_out"], row["width_out"]), (w, h, fn)
                row["source"] = "processor"
            except Exception as e:  # noqa: BLE001
                row["error"] = f"{type(e).__name__}: {e}"
                row["source"] = "processor"
        else:
            if fn[0] == "error" or 0 in fn:
                raise RuntimeError(f"{w}x{h}: too large to run, and its size would fail: {fn}")
            row["height_out"], row["width_out"] = fn
            row["source"] = "get_resize_output_image_size"
        if "error" in row:
            row["size_function"] = list(fn) if fn[0] != "error" else None
        rows.append(row)
    doc = {
        "description": "DPTImageProcessor (transformers 5.27.1, V2 preprocessor_config) output pixel_values "
        "(height, width) for input images of (width, height); 'error' where the processor raises. "
        "'size_function' is what get_resize_output_image_size returned before the resize failed.",
        "target": [518, 518],
        "ensure_multiple_of": 14,
        "keep_aspect_ratio": True,
        "seed_random_pairs": SEED_SIZE_RULE,
        "cases": rows,
    }
    (out / "size_rule.json").write_text(json.dumps(doc, indent=1) + "\n")
    return {"file": "size_rule.json", "count": len(rows), "errors": sum("error" in r for r in rows)}


# --------------------------------------------------------------------------------------------


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(TORCH_THREADS)
    torch.use_deterministic_algorithms(True)
    transformers.utils.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    log: list[str] = []

    models = build_models(out, log)
    images = make_images(out / "images")
    pipe_cases = run_pipeline_cases(out, out / "images", log)
    pipe_cases["preprocess"]["normalize_lut"] = normalize_lut(out, out / "models" / "tiny-relative")
    fwd_cases = run_forward_cases(out, log)
    sr = size_rule(out, out / "models" / "tiny-relative")

    cases = {}
    for part in (pipe_cases, fwd_cases):
        for k, v in part.items():
            cases.setdefault(k, {}).update(v)

    for line in log:
        print(line)
    # Checks on output ranges (printed above, asserted loosely so that a bad seed cannot slip through).
    for k, v in [*cases["tiny-relative"].items(), *cases["micro-relative"].items()]:
        assert v["raw_positive_fraction"] > 0.9, (k, v["raw_positive_fraction"])
        assert v["raw_depth"]["std"] > 0.2, (k, v["raw_depth"])
    for k, v in cases["tiny-metric"].items():
        r = v["raw_depth"]
        assert 0.1 < r["min"] and r["max"] < 19.9 and 1.0 < r["p01"] and r["p99"] < 19.0, (k, r)
        assert r["std"] > 2.0, (k, r)

    manifest = {
        "generator": "scripts/reference/export_depth_anything.py",
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "transformers": transformers.__version__,
            "pillow": PIL.__version__,
            "numpy": np.__version__,
            "safetensors": safetensors.__version__,
            "platform": platform.platform(),
            "torch_threads": TORCH_THREADS,
        },
        "seeds": {
            "weights": SEED_WEIGHTS,
            "images": SEED_IMAGES,
            "forward_inputs": SEED_FORWARD,
            "size_rule": SEED_SIZE_RULE,
        },
        "preprocessor_config": PREPROCESSOR_CONFIG,
        "normalization": {
            "formula": "pixel_values = (f32(u8) - f32(mean)*255) / (f32(std)*255), f32 true division",
            "mean_times_255": MEAN_255.flatten().tolist(),
            "std_times_255": STD_255.flatten().tolist(),
            "checked": "bit-exact against the processor for every image case",
        },
        "models": models,
        "images": images,
        "size_rule": sr,
        "cases": cases,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"total size of {out}: {dir_size(out) / 1e6:.2f} MB")
    for sub in sorted(p for p in out.iterdir()):
        if sub.is_dir():
            print(f"  {sub.name}: {dir_size(sub) / 1e6:.2f} MB")


if __name__ == "__main__":
    sys.exit(main())
