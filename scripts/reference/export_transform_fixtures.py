#!/usr/bin/env python3
"""Export the golden fixtures for depthkit's image loading, preprocessing and post-processing.

Writes `crates/depthkit/tests/fixtures/transform/`:

* `resize/*.npy`: uint8 HWC images and their torchvision
  `resize(CHW uint8, (h, w), BICUBIC or BILINEAR, antialias=True)` results (the kernel that
  `DPTImageProcessor` runs on CPU), listed in `manifest.json` under `resize`.
* `images/*`: small PNG/JPEG inputs (RGB, grayscale, RGBA, palette, EXIF-rotated JPEG), each with
  `<name>.decoded.png`, the RGB image `transformers.image_utils.load_image` returns.
* `pipeline/*`: `DPTImageProcessor(**config)(load_image(path)).pixel_values` for several
  processor configs (`configs/*.json`). Small outputs are stored as float32 `.npy`; outputs of the
  Depth Anything V2 config (518) are stored as the resized uint8 image (`.png`) plus an FNV-1a 64
  hash of the little-endian float32 bytes of `pixel_values` (the script checks that normalising
  the stored uint8 image reproduces `pixel_values` bit for bit).
* `bicubic/*.npy`: `F.interpolate(x, size, mode="bicubic", align_corners=False)` on random
  float32 planes.
* `sizes.json`: the processor's output size for many input sizes and configs.
* `depth/*.npy`: the pipeline's `depth` image formula on random and constant arrays.
* `manifest.json`: versions, seed and the list of every case.

Run from the repository root: `/work/pyref/bin/python scripts/reference/export_transform_fixtures.py`.
Deterministic: every random array comes from `numpy.random.default_rng(SEED)` streams.
"""

import io
import json
import math
import platform
import sys
from pathlib import Path

import numpy as np
import PIL
import torch
import torch.nn.functional as F
import torchvision
import transformers
from PIL import Image
from torchvision.transforms.v2 import functional as tvF
from torchvision.transforms.v2.functional import InterpolationMode
from transformers import DPTImageProcessor
from transformers.image_utils import load_image
from transformers.models.dpt.image_processing_dpt import get_resize_output_image_size

SEED = 20240611
OUT = Path(__file__).resolve().parents[2] / "crates/depthkit/tests/fixtures/transform"

# The Depth Anything V2 preprocessor_config.json (docs/reference/depth-anything-v2.md §2.3).
DAV2_CONFIG = {
    "image_processor_type": "DPTImageProcessor",
    "do_resize": True,
    "size": {"height": 518, "width": 518},
    "keep_aspect_ratio": True,
    "ensure_multiple_of": 14,
    "resample": 3,
    "do_rescale": True,
    "rescale_factor": 0.00392156862745098,
    "do_normalize": True,
    "image_mean": [0.485, 0.456, 0.406],
    "image_std": [0.229, 0.224, 0.225],
    "do_pad": False,
    "size_divisor": None,
}

CONFIGS = {
    "dav2": DAV2_CONFIG,
    # Small target, so that pixel_values can be stored in full.
    "small": {**DAV2_CONFIG, "size": {"height": 56, "width": 56}},
    # No aspect ratio, non-square target, another multiple, bilinear, other mean/std.
    "stretch_bilinear": {
        **DAV2_CONFIG,
        "size": {"height": 42, "width": 70},
        "keep_aspect_ratio": False,
        "ensure_multiple_of": 7,
        "resample": 2,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.25, 0.125],
        "_valid_processor_keys": ["images", "do_resize"],
    },
    # No resize at all.
    "no_resize": {**DAV2_CONFIG, "do_resize": False},
    # Rescale only (no normalisation), another factor.
    "rescale_only": {
        **DAV2_CONFIG,
        "size": {"height": 70, "width": 70},
        "do_normalize": False,
        "rescale_factor": 0.5,
    },
    # Centre padding to a multiple of size_divisor after normalisation.
    "pad": {**DAV2_CONFIG, "size": {"height": 56, "width": 56}, "do_pad": True, "size_divisor": 32},
    # Normalise without rescale: mean/std applied to 0..255 values.
    "normalize_only": {
        **DAV2_CONFIG,
        "size": {"height": 84, "width": 84},
        "do_rescale": False,
        "image_mean": [100.0, 120.5, 90.25],
        "image_std": [50.0, 60.0, 70.0],
    },
}


def fnv1a64(data: bytes) -> str:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def structured(rng, h, w, noise=6.0):
    """A smooth image with hard 0/255 edges (exercises clamping) and some noise."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 127.5 + 127.5 * np.sin(xx / max(w, 1) * 7.0 + yy / max(h, 1) * 3.0)
    g = np.where((xx // 5 + yy // 5) % 2 == 0, 255.0, 0.0)
    b = 255.0 * xx / max(w - 1, 1)
    img = np.stack([r, g, b], axis=-1) + rng.normal(0, noise, (h, w, 3))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def random_img(rng, h, w):
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def tv_resize(img_hwc, out_h, out_w, mode):
    t = torch.from_numpy(img_hwc).permute(2, 0, 1)  # CHW view of HWC memory, as the processor has
    out = tvF.resize(t, [out_h, out_w], interpolation=mode, antialias=True)
    return out.permute(1, 2, 0).contiguous().numpy()


def export_resize(rng, manifest):
    d = OUT / "resize"
    d.mkdir(parents=True, exist_ok=True)
    cases = [
        # (in_h, in_w, out_h, out_w, kind, filter)
        (48, 64, 37, 50, "random", "bicubic"),
        (48, 64, 37, 50, "structured", "bicubic"),
        (30, 40, 70, 98, "structured", "bicubic"),
        (30, 40, 70, 98, "random", "bicubic"),
        (31, 17, 23, 41, "random", "bicubic"),
        (1, 9, 5, 4, "random", "bicubic"),
        (9, 1, 1, 7, "random", "bicubic"),
        (1, 1, 3, 5, "random", "bicubic"),
        (5, 200, 14, 28, "structured", "bicubic"),
        (200, 3, 10, 150, "random", "bicubic"),
        (20, 20, 20, 35, "structured", "bicubic"),
        (20, 20, 9, 20, "structured", "bicubic"),
        (77, 103, 14, 14, "structured", "bicubic"),
        (16, 16, 16, 16, "random", "bicubic"),
        (120, 160, 518, 686, "structured", "bicubic"),
        (48, 64, 37, 50, "random", "bilinear"),
        (30, 40, 70, 98, "structured", "bilinear"),
        (1, 9, 5, 4, "random", "bilinear"),
        (5, 200, 14, 28, "structured", "bilinear"),
    ]
    out = []
    for i, (ih, iw, oh, ow, kind, filt) in enumerate(cases):
        noise = 1.0 if oh * ow > 10000 else 6.0
        img = random_img(rng, ih, iw) if kind == "random" else structured(rng, ih, iw, noise)
        mode = InterpolationMode.BICUBIC if filt == "bicubic" else InterpolationMode.BILINEAR
        res = tv_resize(img, oh, ow, mode)
        assert res.shape == (oh, ow, 3)
        name = f"{i:02d}_{kind}_{filt}_{ih}x{iw}_to_{oh}x{ow}"
        np.save(d / f"{name}.in.npy", img)
        if (ih, iw) == (120, 160):
            # Large output: store as PNG (lossless, compresses well).
            Image.fromarray(res).save(d / f"{name}.out.png", optimize=True)
            out_file = f"resize/{name}.out.png"
        else:
            np.save(d / f"{name}.out.npy", res)
            out_file = f"resize/{name}.out.npy"
        out.append({"input": f"resize/{name}.in.npy", "output": out_file, "filter": filt,
                    "out_h": oh, "out_w": ow})
    manifest["resize"] = out


def make_images(rng):
    d = OUT / "images"
    d.mkdir(parents=True, exist_ok=True)
    imgs = {}
    rgb = structured(rng, 150, 200, 1.5)
    Image.fromarray(rgb).save(d / "rgb.png")
    imgs["rgb.png"] = None
    Image.fromarray(structured(rng, 120, 160, 1.5)).save(d / "photo.jpg", quality=90)
    imgs["photo.jpg"] = None
    # 4:4:4 JPEG: no chroma subsampling.
    Image.fromarray(structured(rng, 96, 72, 1.5)).save(d / "photo444.jpg", quality=95, subsampling=0)
    imgs["photo444.jpg"] = None
    gray = structured(rng, 130, 90, 1.5)[..., 0]
    Image.fromarray(gray, mode="L").save(d / "gray.png")
    imgs["gray.png"] = None
    rgba = np.concatenate([structured(rng, 100, 120, 1.5), rng.integers(0, 256, (100, 120, 1), dtype=np.uint8)], -1)
    Image.fromarray(rgba, mode="RGBA").save(d / "rgba.png")
    imgs["rgba.png"] = None
    pal = Image.fromarray(structured(rng, 100, 100, 1.5)).quantize(colors=32, method=Image.Quantize.MEDIANCUT)
    assert pal.mode == "P"
    pal.save(d / "palette.png")
    imgs["palette.png"] = None
    # EXIF orientation 6 (rotate 90 CW to display): stored 80x120 (h x w), upright 120x80.
    rot = Image.fromarray(structured(rng, 80, 120, 1.5))
    exif = Image.Exif()
    exif[0x0112] = 6
    rot.save(d / "exif_rot6.jpg", quality=92, exif=exif.tobytes())
    imgs["exif_rot6.jpg"] = None
    # Orientation 3 (rotate 180) on a PNG? PNG eXIf support varies; keep JPEG only, plus a mirrored one.
    mir = Image.fromarray(structured(rng, 64, 90, 1.5))
    exif = Image.Exif()
    exif[0x0112] = 5
    mir.save(d / "exif_rot5.jpg", quality=92, exif=exif.tobytes())
    imgs["exif_rot5.jpg"] = None
    # Larger than 518 on both sides (downscale path of the pipeline,
    # docs/reference/depth-anything-v2.md §3.5 A); noise-free so that it compresses.
    Image.fromarray(structured(rng, 560, 640, 0.0)).save(d / "large.png", optimize=True)
    imgs["large.png"] = None
    # A PNG whose extension lies (it is a PNG named .jpg).
    Image.fromarray(structured(rng, 40, 50, 1.5)).save(d / "png_named.jpg", format="PNG")
    imgs["png_named.jpg"] = None
    # Progressive JPEG (several scans: exercises the completeness check).
    Image.fromarray(structured(rng, 48, 64, 1.5)).save(d / "progressive.jpg", quality=90, progressive=True)
    imgs["progressive.jpg"] = None
    return list(imgs)


def export_pipeline(rng, manifest):
    names = make_images(rng)
    cfg_dir = OUT / "configs"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    pdir = OUT / "pipeline"
    pdir.mkdir(parents=True, exist_ok=True)
    for cname, cfg in CONFIGS.items():
        (cfg_dir / f"{cname}.json").write_text(json.dumps(cfg, indent=2) + "\n")

    decoded = {}
    img_entries = []
    for n in names:
        path = OUT / "images" / n
        im = load_image(str(path))
        arr = np.asarray(im)
        assert arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3
        src = Image.open(path)
        if src.format == "PNG" and src.mode == "RGB":
            # The file itself holds exactly the decoded pixels.
            assert np.array_equal(np.asarray(src), arr)
            dec = f"images/{n}"
        else:
            Image.fromarray(arr).save(OUT / "images" / f"{n}.decoded.png", optimize=True)
            dec = f"images/{n}.decoded.png"
        decoded[n] = arr
        img_entries.append({"file": f"images/{n}", "decoded": dec, "format": src.format,
                            "mode": src.mode, "height": arr.shape[0], "width": arr.shape[1]})
    manifest["images"] = img_entries

    cases = []
    plan = {
        "dav2": ["rgb.png", "photo.jpg", "gray.png", "rgba.png", "palette.png", "exif_rot6.jpg", "large.png"],
        "small": names,
        "stretch_bilinear": ["rgb.png", "gray.png", "exif_rot5.jpg", "large.png"],
        "no_resize": ["png_named.jpg", "photo444.jpg"],
        "rescale_only": ["rgb.png", "palette.png"],
        "normalize_only": ["rgba.png"],
        "pad": ["rgb.png", "gray.png"],
    }
    for cname, imgs in plan.items():
        proc = DPTImageProcessor(**CONFIGS[cname])
        for n in imgs:
            pv = proc(images=load_image(str(OUT / "images" / n)), return_tensors="pt").pixel_values
            assert pv.dtype == torch.float32 and pv.shape[0] == 1
            pv = pv[0].numpy()
            c, h, w = pv.shape
            entry = {"config": f"configs/{cname}.json", "image": f"images/{n}", "height": h, "width": w,
                     "fnv1a64": fnv1a64(pv.astype("<f4").tobytes())}
            stem = f"{cname}__{n.replace('.', '_')}"
            if cname == "dav2":
                # Store the resized uint8 image; check that it reproduces pixel_values exactly.
                cfg = CONFIGS[cname]
                resized = tv_resize(decoded[n], h, w, InterpolationMode.BICUBIC)
                mean = torch.tensor(cfg["image_mean"]) * (1.0 / cfg["rescale_factor"])
                std = torch.tensor(cfg["image_std"]) * (1.0 / cfg["rescale_factor"])
                again = (torch.from_numpy(resized).permute(2, 0, 1).float() - mean[:, None, None]) / std[:, None, None]
                assert torch.equal(again, torch.from_numpy(pv)), f"uint8 round trip failed for {n}"
                Image.fromarray(resized).save(pdir / f"{stem}.resized.png", optimize=True)
                entry["resized"] = f"pipeline/{stem}.resized.png"
            else:
                np.save(pdir / f"{stem}.npy", pv)
                entry["pixel_values"] = f"pipeline/{stem}.npy"
            cases.append(entry)
    manifest["pipeline"] = cases


def export_bicubic(rng, manifest):
    d = OUT / "bicubic"
    d.mkdir(parents=True, exist_ok=True)
    cases = [
        # (planes, in_h, in_w, out_h, out_w)
        (16, 37, 37, 37, 49),
        (4, 37, 37, 46, 37),
        (2, 13, 17, 40, 51),
        (2, 50, 60, 17, 23),
        (3, 9, 9, 9, 9),
        (1, 37, 37, 37, 38),
        (1, 1, 1, 5, 7),
        (1, 1, 8, 3, 1),
        (1, 8, 1, 1, 3),
        (2, 74, 98, 64, 80),
        (1, 37, 49, 150, 200),
    ]
    out = []
    for i, (p, ih, iw, oh, ow) in enumerate(cases):
        x = (rng.standard_normal((p, ih, iw)) * 3.0 + 1.0).astype(np.float32)
        y = F.interpolate(torch.from_numpy(x)[None], size=(oh, ow), mode="bicubic", align_corners=False)[0]
        name = f"{i:02d}_{p}x{ih}x{iw}_to_{oh}x{ow}"
        np.save(d / f"{name}.in.npy", x)
        np.save(d / f"{name}.out.npy", y.numpy())
        out.append({"input": f"bicubic/{name}.in.npy", "output": f"bicubic/{name}.out.npy",
                    "planes": p, "out_h": oh, "out_w": ow})
    manifest["bicubic"] = out


class _Shape:
    def __init__(self, h, w):
        self.shape = (3, h, w)


def export_sizes(rng, manifest):
    hw = [(768, 1024), (480, 640), (1080, 1920), (240, 320), (3024, 4032), (4032, 3024), (518, 700),
          (1036, 1022), (1078, 1036), (14, 14), (7000, 100), (100, 2000), (100, 10000), (10000, 100),
          (1, 1), (1, 2000), (518, 518), (517, 519), (300, 200), (200, 300)]
    hw += [(int(a), int(b)) for a, b in rng.integers(1, 3000, (40, 2))]
    size_cfgs = {
        "dav2": ((518, 518), True, 14),
        "noaspect_384": ((384, 384), False, 1),
        "rect_98x140_m7": ((98, 140), False, 7),
        "aspect_rect_200x300_m32": ((200, 300), True, 32),
    }
    out = []
    for cname, (size, keep, mult) in size_cfgs.items():
        for h, w in hw:
            s = get_resize_output_image_size(_Shape(h, w), size, keep, mult)
            out.append({"config": cname, "size": list(size), "keep_aspect_ratio": keep, "multiple": mult,
                        "in": [h, w], "out": [int(s.height), int(s.width)]})
    (OUT / "sizes.json").write_text(json.dumps(out, indent=1) + "\n")
    # The processor itself raises on a zero side: check the claim for W x H = 10000 x 100.
    proc = DPTImageProcessor(**DAV2_CONFIG)
    try:
        proc(images=Image.new("RGB", (10000, 100)), return_tensors="pt")
        zero_raises = False
    except Exception:  # noqa: BLE001
        zero_raises = True
    manifest["sizes"] = {"file": "sizes.json", "zero_side_raises": zero_raises}


def depth_formula(depth):
    with np.errstate(invalid="ignore", divide="ignore"):
        d = (depth - depth.min()) / (depth.max() - depth.min())
        return (d * 255).astype("uint8")


def export_depth(rng, manifest):
    d = OUT / "depth"
    d.mkdir(parents=True, exist_ok=True)
    arrays = {
        "normal": rng.standard_normal((37, 53)).astype(np.float32) * 2.5 + 4.0,
        "uniform_big": rng.uniform(-1e3, 5e4, (64, 48)).astype(np.float32),
        "tiny_range": (1.0 + rng.uniform(0, 1e-5, (20, 30))).astype(np.float32),
        "constant": np.full((10, 12), 3.25, dtype=np.float32),
        "single": np.array([[7.0]], dtype=np.float32),
        "ramp": np.linspace(0, 1, 256 * 3, dtype=np.float32).reshape(3, 256),
    }
    out = []
    for n, a in arrays.items():
        u = depth_formula(a)
        np.save(d / f"{n}.in.npy", a)
        np.save(d / f"{n}.out.npy", u)
        out.append({"input": f"depth/{n}.in.npy", "output": f"depth/{n}.out.npy"})
    manifest["depth"] = out


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    manifest = {
        "generator": "scripts/reference/export_transform_fixtures.py",
        "seed": SEED,
        "versions": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "transformers": transformers.__version__,
            "pillow": PIL.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": platform.machine(),
        },
    }
    rng = np.random.default_rng(SEED)
    export_resize(np.random.default_rng([SEED, 1]), manifest)
    export_pipeline(np.random.default_rng([SEED, 2]), manifest)
    export_bicubic(np.random.default_rng([SEED, 3]), manifest)
    export_sizes(np.random.default_rng([SEED, 4]), manifest)
    export_depth(np.random.default_rng([SEED, 5]), manifest)
    del rng
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"wrote {OUT} ({total / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
