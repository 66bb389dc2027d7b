#!/usr/bin/env python3
"""Export Video Depth Anything reference fixtures from the official implementation.

Runs the official code of github.com/DepthAnything/Video-Depth-Anything at the pinned commit
(`PINNED_COMMIT`; every source file it imports is checked against its sha256 below) on
random weights and writes `crates/depthkit/tests/fixtures/video_depth_anything/` (layout in
scripts/reference/README.md). Deterministic: hashed weights, computed inputs, one torch thread.

The official checkout is given with `--official DIR` or the environment variable
`VDA_OFFICIAL`, e.g.

    git clone https://github.com/DepthAnything/Video-Depth-Anything /tmp/vda
    git -C /tmp/vda checkout 4f5ae23172ba60fd7bc11ef671cca678842c7072
    /work/pyref/bin/python -m pip install einops easydict   # the official code imports them
    VDA_OFFICIAL=/tmp/vda /work/pyref/bin/python scripts/reference/export_video_depth_anything.py

Two models, both built by the official classes:
* `tiny`: the official `VideoDepthAnything` whose DINOv2 is the official `DinoVisionTransformer`
  at a smaller size (hidden 48, 5 blocks, 3 heads, the real 37x37+1 position table, the options
  `DINOv2()` passes: LayerScale 1.0, interpolate_offset 0.1) and whose head is the official
  `DPTHeadTemporal` built for it (features 32, out_channels [16, 32, 32, 64], 32 frames, ape).
  The constructor takes `features`/`out_channels` but always builds a full-size backbone, so the
  backbone, the head (which reads the backbone's width) and `intermediate_layer_idx` are
  replaced after construction with the same classes at other sizes; no official code is changed.
  Its weights are also written as an official-layout `.pth` (`torch.save(state_dict)`).
* `vits`: the official Small geometry (`encoder='vits', features=64, out_channels=[48, 96, 192,
  384]`), for one forward only.

Weights are not stored (except the tiny `.pth`): each parameter is a pure function of its
official name and element index (`hash_uniform`, as in export_unet_fixtures.py), recomputed by
the Rust tests from `init_spec`. The motion modules' `proj_out`, zero-initialised upstream (so
that a fresh temporal head is the identity), gets random values too. The `pos_encoder.pe`
buffers are the official sinusoid tables (in the `.pth`; the Rust tests compute them).
`head.scratch.output_conv2.2` is calibrated (weight scaled, bias set) so that the last
pre-activation has mean 2.5 and std 1 on the first forward input: a relative output, mostly
positive.

Cases:
* `forward`: the model's `forward` (B x T x 3 x H x W -> B x T x H x W) on computed inputs.
* `windowed`: `infer_video_depth` (32-frame windows, 10 overlapping frames of which 2 are the
  keyframes 0 and 12, scale and shift fitted between windows, 8 frames blended) on computed
  uint8 videos, with `input_size` 70 so the frames are small; the fitted scale and shift of
  every window are recorded (a wrapper around the module's `compute_scale_and_shift`).
* `streaming`: the streaming class `video_depth_stream.VideoDepthAnything`,
  `infer_video_depth_one` frame after frame, with the same weights.

Usage: export_video_depth_anything.py [--official DIR] [--out DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import sys
from importlib.metadata import version
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from export_depth_anything import input_pattern, mix32, save_sample, sha256  # noqa: E402
from export_unet_fixtures import hash_uniform as unet_hash_uniform  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO_ROOT / "crates/depthkit/tests/fixtures/video_depth_anything"
PINNED_COMMIT = "4f5ae23172ba60fd7bc11ef671cca678842c7072"
# sha256 of the official files at PINNED_COMMIT (`git show <commit>:<path> | sha256sum`).
OFFICIAL_FILES = {
    "video_depth_anything/video_depth.py": "208e882d60a41434b3a0d9935a7025b01cce0756c17b3d889c6db0c4c945eb29",
    "video_depth_anything/video_depth_stream.py": "23ebab70525f318cf0bfeba38dfcac3f1c345ba50aaa1bb5c6dbae671b0caa6d",
    "video_depth_anything/dpt_temporal.py": "b80c448f4fe66d0ca7092be887c0ea3925a4ce7c03cffa0083480e7e2f55805d",
    "video_depth_anything/dpt.py": "4751fac16206892889d74fd7f564f275e0efa3a903172c9350a1b55ed850c7d8",
    "video_depth_anything/dinov2.py": "d22df8d0da44c8525ebed898fd9c33b3acfcda919a84d577cc2a08bfd3d50ac1",
    "video_depth_anything/motion_module/motion_module.py": "73d6a9cee40681532ae2603dd426405e840dc5c592a313005fa367f6fe4c69e8",
    "video_depth_anything/motion_module/attention.py": "15e4049641f04f73027ea520ada3ba2c81196cea1339f0d6a6063d944df61c8b",
    "video_depth_anything/util/blocks.py": "8a9fde84bddbfa2498b5f5ef06895ddc941c1fc12c5919e9891fad481997b7dd",
    "video_depth_anything/util/transform.py": "a97df1dbb687457a40c387fdc3482edee7ddc5c142c7d2735ca6235a8ae2885f",
    "utils/util.py": "f02cf85f5a9543ce0f832a4fde1492076026650c8eb25c6a8cc4315bf67a8ed2",
    "video_depth_anything/dinov2_layers/attention.py": "0d2410ce8b8b4499a6b0cdab939ae2bceab8971efd8660d999b0f3088f28cbf7",
    "video_depth_anything/dinov2_layers/block.py": "093266ea08084c7cce7b8ddd779ecfaaa13055735faa8a7d68b5924f385b395b",
    "video_depth_anything/dinov2_layers/__init__.py": "e3c28c7b775165b6844000eb69f44d104d6c3803ac7da5d59f6ac3ecfb46d9d8",
    "video_depth_anything/dinov2_layers/mlp.py": "c18c5b3f021408597a473bb710070ec3fb3b39f5a2e42e88ae83ced425a608b5",
    "video_depth_anything/dinov2_layers/patch_embed.py": "b3f82e19926c9cfb63f10136aca5e8a723bde1ad62dae1d04f90d405f9439baf",
    "video_depth_anything/dinov2_layers/layer_scale.py": "356817b5d1390737128cbcc03a5333fd3060b73beae478772282ccb851d0ef85",
    "video_depth_anything/dinov2_layers/drop_path.py": "949100aac4d9c19c9d65319dbd362886c5d46a72d7586ba4fd500e9f1d51570c",
    "video_depth_anything/dinov2_layers/swiglu_ffn.py": "df81d9901240214edc1831ce1b77558dcd6227b29a2f000fc5f546df55d2d09a",
}

INIT_SEED = 20250601  # mixed into every parameter's hash
SEED_FORWARD = 4321
SEED_VIDEO = 77
TORCH_THREADS = 1

TINY = {
    "hidden": 48,
    "layers": 5,
    "heads": 3,
    "layer_idx": [1, 2, 3, 4],  # 0-based blocks, as `intermediate_layer_idx`
    "features": 32,
    "out_channels": [16, 32, 32, 64],
    "num_frames": 32,
}
VITS = {"features": 64, "out_channels": [48, 96, 192, 384]}
HEAD_TARGET = (2.5, 1.0)
CALIBRATED = "head.scratch.output_conv2.2"

FORWARD_CASES = {
    "tiny": {"forward_b1_t5_70x98": [1, 5, 3, 70, 98], "forward_b2_t3_42x56": [2, 3, 3, 42, 56]},
    "vits": {"forward_b1_t3_70x98": [1, 3, 3, 70, 98]},
}
# name -> (frames, height, width, input_size, metric)
WINDOWED_CASES = {
    "windowed_50": (50, 72, 100, 70, False),
    "windowed_wide_7": (7, 72, 200, 70, False),
    "windowed_metric_30": (30, 72, 100, 70, True),
}
STREAMING_CASES = {"streaming_14": (14, 72, 100, 70)}



# --------------------------------------------------------------------------------------------
# the official code


def official_root(arg: str | None) -> Path:
    root = arg or os.environ.get("VDA_OFFICIAL")
    if not root:
        sys.exit("give the official checkout with --official DIR or VDA_OFFICIAL (see the docstring)")
    root = Path(root).resolve()
    for rel, want in OFFICIAL_FILES.items():
        path = root / rel
        if not path.is_file():
            sys.exit(f"{path}: missing; is {root} a Video-Depth-Anything checkout?")
        got = sha256(path)
        if got != want:
            sys.exit(f"{path}: sha256 {got} is not the file at {PINNED_COMMIT}; check out that commit")
    return root


def import_official(root: Path):
    sys.path.insert(0, str(root))
    import video_depth_anything.video_depth as vd
    import video_depth_anything.video_depth_stream as vds
    from video_depth_anything.dinov2 import DinoVisionTransformer
    from video_depth_anything.dinov2_layers import MemEffAttention, NestedTensorBlock as Block
    from video_depth_anything.dpt_temporal import DPTHeadTemporal
    from video_depth_anything.util.transform import NormalizeImage, PrepareForNet, Resize

    return {
        "vd": vd,
        "vds": vds,
        "DinoVisionTransformer": DinoVisionTransformer,
        "Block": Block,
        "MemEffAttention": MemEffAttention,
        "DPTHeadTemporal": DPTHeadTemporal,
        "Resize": Resize,
        "NormalizeImage": NormalizeImage,
        "PrepareForNet": PrepareForNet,
    }


def build(off, cls, geometry: str, **kw):
    """The official model `cls` (the offline or the streaming class) at `geometry`."""
    if geometry == "vits":
        return cls(encoder="vits", **VITS, **kw)
    t = TINY
    model = cls(encoder="vits", features=t["features"], out_channels=t["out_channels"], num_frames=t["num_frames"], **kw)
    model.pretrained = off["DinoVisionTransformer"](
        img_size=518,
        patch_size=14,
        embed_dim=t["hidden"],
        depth=t["layers"],
        num_heads=t["heads"],
        mlp_ratio=4,
        block_fn=partial(off["Block"], attn_class=off["MemEffAttention"]),
        init_values=1.0,
        ffn_layer="mlp",
        block_chunks=0,
        num_register_tokens=0,
        interpolate_antialias=False,
        interpolate_offset=0.1,
    )
    model.intermediate_layer_idx = {"vits": list(t["layer_idx"])}
    model.head = off["DPTHeadTemporal"](
        t["hidden"], t["features"], False, out_channels=t["out_channels"], use_clstoken=False,
        num_frames=t["num_frames"], pe="ape",
    )
    return model


def depthkit_config(geometry: str) -> dict:
    """The model's depthkit `config.json` (what `VideoDepthAnythingConfig` reads)."""
    if geometry == "vits":
        backbone = {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6, "out_indices": [3, 6, 9, 12]}
        features, out_channels, frames = VITS["features"], VITS["out_channels"], 32
    else:
        t = TINY
        backbone = {
            "hidden_size": t["hidden"],
            "num_hidden_layers": t["layers"],
            "num_attention_heads": t["heads"],
            "out_indices": [i + 1 for i in t["layer_idx"]],
        }
        features, out_channels, frames = t["features"], t["out_channels"], t["num_frames"]
    return {
        "model_type": "video_depth_anything",
        "backbone_config": {**backbone, "image_size": 518, "patch_size": 14},
        "features": features,
        "out_channels": out_channels,
        "num_frames": frames,
        "pos_embedding": "ape",
        "metric": False,
    }


# --------------------------------------------------------------------------------------------
# hashed weights


def hash_uniform(name: str, n: int) -> np.ndarray:
    """u_i in [0, 1), f64: export_unet_fixtures.py's hashed uniforms under this script's INIT_SEED."""
    return unet_hash_uniform(name, n, INIT_SEED)


def init_rule(name: str, shape: list[int]) -> tuple[float, float]:
    """(offset, scale): value = offset + scale * (2u - 1). Uniform, so std = scale / sqrt(3)."""
    last = name.rsplit(".", 1)[-1]
    if name in ("pretrained.cls_token", "pretrained.mask_token"):
        return 0.0, math.sqrt(3.0)
    if name == "pretrained.pos_embed":
        return 0.0, 0.7 * math.sqrt(3.0)
    if last == "gamma":  # LayerScale: U(0.2, 1)
        return 0.6, 0.4
    if len(shape) == 1 and last == "weight":  # LayerNorm / GroupNorm
        return 1.0, 0.2 * math.sqrt(3.0)
    if last == "bias":
        return 0.0, 0.1 * math.sqrt(3.0)
    if last == "weight" and len(shape) >= 2:
        # ConvTranspose2d weights are [in, out, k, k]; with k = stride each output sees `in`.
        transposed = ".resize_layers.0." in name or ".resize_layers.1." in name
        fan_in = shape[0] if transposed else shape[1] * int(np.prod(shape[2:]))
        return 0.0, math.sqrt(3.0 / fan_in)
    raise ValueError(f"no init rule for {name} {shape}")


def hashed(spec: dict) -> torch.Tensor:
    n = int(np.prod(spec["shape"]))
    u = hash_uniform(spec["name"], n)
    return torch.from_numpy((spec["offset"] + spec["scale"] * (2.0 * u - 1.0)).reshape(spec["shape"])).float()


def init_model(model) -> list[dict]:
    """Every parameter from its hash; returns the init_spec."""
    spec = []
    with torch.no_grad():
        for name, p in model.named_parameters():
            shape = list(p.shape)
            offset, scale = init_rule(name, shape)
            entry = {"name": name, "shape": shape, "offset": offset, "scale": scale}
            p.copy_(hashed(entry))
            spec.append(entry)
    return spec


def calibrate(model, spec: list[dict], x: torch.Tensor) -> dict:
    """Rescales the last conv so that its pre-activation has HEAD_TARGET's mean and std on x."""
    conv = model.head.scratch.output_conv2[2]
    seen = {}
    hook = conv.register_forward_hook(lambda m, i, o: seen.__setitem__("y", o.detach().double()))
    with torch.no_grad():
        conv.bias.zero_()
        model(x)
    hook.remove()
    y = seen["y"]
    mean, std = y.mean().item(), y.std().item()
    alpha = HEAD_TARGET[1] / std
    by_name = {s["name"]: s for s in spec}
    w, b = by_name[f"{CALIBRATED}.weight"], by_name[f"{CALIBRATED}.bias"]
    w["offset"], w["scale"] = w["offset"] * alpha, w["scale"] * alpha
    b["offset"], b["scale"] = HEAD_TARGET[0] - mean * alpha, 0.0
    with torch.no_grad():
        conv.weight.copy_(hashed(w))
        conv.bias.copy_(hashed(b))
    return {"pre_mean": mean, "pre_std": std, "alpha": alpha}


def load_weights(model, spec: list[dict]) -> None:
    with torch.no_grad():
        params = dict(model.named_parameters())
        assert set(params) == {s["name"] for s in spec}
        for s in spec:
            params[s["name"]].copy_(hashed(s))


# --------------------------------------------------------------------------------------------
# inputs


def video_pattern(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """uint8 [n, h, w, 3] RGB frames: element i (row-major) is the low byte of mix32(i ^ mix32(seed)).
    Noise, not a scene: parity needs only inputs both sides can compute exactly."""
    key = mix32(np.array([seed], dtype=np.uint32))[0]
    idx = np.arange(n * h * w * 3, dtype=np.uint32)
    return (mix32(idx ^ key) & np.uint32(0xFF)).astype(np.uint8).reshape(n, h, w, 3)


def network_input(off, frame: np.ndarray, input_size: int) -> np.ndarray:
    """One frame through the official transform, as `infer_video_depth` builds it (with its
    aspect-ratio rule)."""
    h, w = frame.shape[:2]
    ratio = max(h, w) / min(h, w)
    if ratio > 1.78:
        input_size = int(input_size * 1.777 / ratio)
        input_size = round(input_size / 14) * 14
    resize = off["Resize"](
        width=input_size, height=input_size, resize_target=False, keep_aspect_ratio=True,
        ensure_multiple_of=14, resize_method="lower_bound", image_interpolation_method=cv2.INTER_CUBIC,
    )
    norm = off["NormalizeImage"](mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])
    sample = {"image": frame.astype(np.float32) / 255.0}
    return off["PrepareForNet"]()(norm(resize(sample)))["image"]


# --------------------------------------------------------------------------------------------
# cases


def forward_cases(out: Path, model, geometry: str) -> dict:
    cases = {}
    for i, (case, shape) in enumerate(FORWARD_CASES[geometry].items()):
        seed = SEED_FORWARD + i
        x = input_pattern(shape, seed)
        with torch.no_grad():
            y = model(torch.from_numpy(x)).numpy()
        assert y.shape == (shape[0], shape[1], shape[3], shape[4])
        entry = save_sample(out / geometry / case / "depth.sample.npy", y)
        cases[case] = {
            "input": {"shape": shape, "seed": seed, "pixel_values_sha256": hashlib.sha256(x.tobytes()).hexdigest()},
            "depth": entry,
            "positive_fraction": float((y > 0).mean()),
        }
        print(f"{geometry} {case}: {list(y.shape)} mean {y.mean():.4f} std {y.std():.4f} >0 {(y > 0).mean():.3f}")
    return cases


def windowed_cases(out: Path, off, spec: list[dict]) -> dict:
    vd = off["vd"]
    cases = {}
    real_fit = vd.compute_scale_and_shift
    for i, (case, (n, h, w, input_size, metric)) in enumerate(WINDOWED_CASES.items()):
        fits = []

        def recording_fit(*a, **k):
            s = real_fit(*a, **k)
            fits.append([float(s[0]), float(s[1])])
            return s

        vd.compute_scale_and_shift = recording_fit
        model = build(off, vd.VideoDepthAnything, "tiny", metric=metric).eval()
        load_weights(model, spec)
        seed = SEED_VIDEO + i
        frames = video_pattern(n, h, w, seed)
        depth, fps = model.infer_video_depth(frames, 30, input_size=input_size, device="cpu", fp32=True)
        vd.compute_scale_and_shift = real_fit
        assert depth.shape == (n, h, w) and depth.dtype == np.float32 and fps == 30
        x0 = network_input(off, frames[0], input_size)
        cases[case] = {
            "frames": {"n": n, "height": h, "width": w, "seed": seed, "sha256": hashlib.sha256(frames.tobytes()).hexdigest()},
            "input_size": input_size,
            "metric": metric,
            "network_input_shape": list(x0.shape),
            "first_input": save_sample(out / "tiny" / case / "first_input.sample.npy", x0),
            "windows": (n + 21) // 22,
            "fits": fits,
            "depth": save_sample(out / "tiny" / case / "depth.sample.npy", depth),
        }
        print(f"{case}: {n} frames {w}x{h} -> input {list(x0.shape)}, fits {fits}, depth mean {depth.mean():.4f}")
    return cases


def streaming_cases(out: Path, off, spec: list[dict]) -> dict:
    cases = {}
    for i, (case, (n, h, w, input_size)) in enumerate(STREAMING_CASES.items()):
        model = build(off, off["vds"].VideoDepthAnything, "tiny").eval()
        load_weights(model, spec)
        seed = SEED_VIDEO + 10 + i
        frames = video_pattern(n, h, w, seed)
        depths = np.stack([model.infer_video_depth_one(f, input_size=input_size, device="cpu", fp32=True) for f in frames])
        assert depths.shape == (n, h, w) and depths.dtype == np.float32
        cases[case] = {
            "frames": {"n": n, "height": h, "width": w, "seed": seed, "sha256": hashlib.sha256(frames.tobytes()).hexdigest()},
            "input_size": input_size,
            "depth": save_sample(out / "tiny" / case / "depth.sample.npy", depths),
        }
        print(f"{case}: {n} frames, depth mean {depths.mean():.4f}")
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official", help="the Video-Depth-Anything checkout (default: $VDA_OFFICIAL)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    root = official_root(args.official)
    torch.set_num_threads(TORCH_THREADS)
    torch.manual_seed(0)
    off = import_official(root)
    out = args.out
    if out.exists():
        for p in sorted(out.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    out.mkdir(parents=True, exist_ok=True)

    models = {}
    for geometry in ("tiny", "vits"):
        model = build(off, off["vd"].VideoDepthAnything, geometry).eval()
        spec = init_model(model)
        first = next(iter(FORWARD_CASES[geometry].values()))
        calib = calibrate(model, spec, torch.from_numpy(input_pattern(first, SEED_FORWARD)))
        buffers = {k: list(v.shape) for k, v in model.state_dict().items() if k not in dict(model.named_parameters())}
        assert all(k.endswith("pos_encoder.pe") for k in buffers), buffers
        models[geometry] = {
            "config": depthkit_config(geometry),
            "parameters": int(sum(int(np.prod(s["shape"])) for s in spec)),
            "init_spec": spec,
            "buffers": buffers,
            "calibration": calib,
            "forward": forward_cases(out, model, geometry),
        }
        if geometry == "tiny":
            d = out / "models" / "tiny"
            d.mkdir(parents=True, exist_ok=True)
            pth = d / "video_depth_anything_tiny.pth"
            torch.save(model.state_dict(), pth)
            (d / "config.json").write_text(json.dumps(depthkit_config("tiny"), indent=2) + "\n")
            reloaded = torch.load(pth, map_location="cpu")
            ref = model.state_dict()
            assert set(reloaded) == set(ref) and all(torch.equal(reloaded[k], ref[k]) for k in ref)
            models[geometry]["pth"] = {"file": "models/tiny/video_depth_anything_tiny.pth", "sha256": sha256(pth), "tensors": len(ref)}
            tiny_spec = spec
        print(f"{geometry}: {models[geometry]['parameters']} parameters, calibration {calib}")

    manifest = {
        "generator": "scripts/reference/export_video_depth_anything.py",
        "official": {
            "repository": "https://github.com/DepthAnything/Video-Depth-Anything",
            "commit": PINNED_COMMIT,
            "files_sha256": OFFICIAL_FILES,
            "settings": {"INFER_LEN": off["vd"].INFER_LEN, "OVERLAP": off["vd"].OVERLAP, "KEYFRAMES": off["vd"].KEYFRAMES, "INTERP_LEN": off["vd"].INTERP_LEN},
        },
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "opencv": cv2.__version__,
            "einops": version("einops"),
            "easydict": version("easydict"),
        },
        "platform": platform.platform(),
        "torch_threads": TORCH_THREADS,
        "init": {
            "seed": INIT_SEED,
            "hash": "u = (splitmix64_mix((fnv1a64(name) ^ seed) + (i + 1) * 0x9E3779B97F4A7C15) >> 11) * 2^-53; "
            "value = offset + scale * (2u - 1) in float64, then float32",
            "buffers": "pos_encoder.pe: the official sinusoid table [1, num_frames, C] (not hashed)",
            "calibrated": CALIBRATED,
        },
        "inputs": {
            "forward": "export_depth_anything.input_pattern(shape, seed) (see that script)",
            "video": "uint8 [n, h, w, 3]: element i (row-major) = mix32(i ^ mix32(seed)) & 0xFF",
        },
        "models": models,
        "windowed": windowed_cases(out, off, tiny_spec),
        "streaming": streaming_cases(out, off, tiny_spec),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {out} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
