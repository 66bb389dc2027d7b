#!/usr/bin/env python3
"""JPEG decoding fixtures: small JPEGs and what Pillow decodes them to.

Writes crates/depthkit/tests/fixtures/jpeg/: the JPEG files, and manifest.json with, per file,
Pillow's decode exactly as transformers' `load_image` does it (`Image.open`,
`ImageOps.exif_transpose`, `convert("RGB")`): the size, the sha256 of the RGB bytes and a few
pixels. The decoded images themselves are not stored (the folder stays small).

Pillow makes the JPEGs with 4:4:4 / 4:2:2 / 4:2:0 chroma, progressive, restart markers,
optimised Huffman tables, grayscale, CMYK (Adobe marker, inverted), RGB (`keep_rgb`), odd sizes
and every EXIF orientation. Pillow cannot write other sampling factors (4:4:0, 4:1:1, mixed) or
YCCK: those (EXTERNAL) are made by libjpeg-turbo's `cjpeg` and by TurboJPEG's `tjCompress2` on
CMYK pixels (which it stores as YCCK), from Debian's libjpeg-turbo-progs and libturbojpeg0
(`apt-get install -y libjpeg-turbo-progs`; versions in the manifest).

    /work/pyref/bin/python scripts/reference/export_jpeg_fixtures.py
"""

import ctypes
import ctypes.util
import hashlib
import io
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import PIL
from PIL import Image, ImageOps, features

SEED = 20261218
OUT = Path(__file__).resolve().parents[2] / "crates/depthkit/tests/fixtures/jpeg"

# Pillow cannot write these: other sampling factors (cjpeg, from Debian's libjpeg-turbo-progs)
# and YCCK (TurboJPEG's tjCompress2 on CMYK pixels, which it stores as YCCK with Adobe transform 2;
# Debian's libturbojpeg0, called through ctypes). name -> (width, height, how).
EXTERNAL = {
    "s440_37x29.jpg": (37, 29, "cjpeg -quality 85 -progressive -sample 1x2,1x1,1x1 (4:4:0)"),
    "s411_53x21.jpg": (53, 21, "cjpeg -quality 85 -progressive -sample 4x1,1x1,1x1 (4:1:1)"),
    "mixed_cb22_cr21_40x30.jpg": (40, 30, "cjpeg -quality 85 -progressive -sample 2x2,1x1,1x2 (Cb 2x2, Cr 2x1)"),
    "ycck_s420_40x30.jpg": (40, 30, "tjCompress2 TJPF_CMYK, TJSAMP_420, quality 85, TJFLAG_PROGRESSIVE (YCCK)"),
}


def cjpeg(img, args):
    """JPEG bytes of an RGB image from libjpeg-turbo's cjpeg (PPM on stdin)."""
    ppm = io.BytesIO()
    img.save(ppm, "PPM")
    cmd = ["cjpeg", *args]
    return subprocess.run(cmd, input=ppm.getvalue(), check=True, capture_output=True).stdout


def turbojpeg_cmyk(cmyk):
    """JPEG bytes of a CMYK image (H x W x 4 uint8) from TurboJPEG, which encodes CMYK as YCCK."""
    tj = ctypes.CDLL(ctypes.util.find_library("turbojpeg") or "libturbojpeg.so.0")
    tj.tjInitCompress.restype = ctypes.c_void_p
    tj.tjCompress2.argtypes = [
        ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int,
        ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_ulong), ctypes.c_int, ctypes.c_int,
        ctypes.c_int,
    ]
    tj.tjFree.argtypes = [ctypes.c_void_p]
    tj.tjDestroy.argtypes = [ctypes.c_void_p]
    TJPF_CMYK, TJSAMP_420, TJFLAG_PROGRESSIVE = 11, 2, 16384
    h, w, _ = cmyk.shape
    handle = tj.tjInitCompress()
    assert handle
    buf, size = ctypes.c_void_p(), ctypes.c_ulong(0)
    src = np.ascontiguousarray(cmyk).tobytes()
    rc = tj.tjCompress2(handle, src, w, w * 4, h, TJPF_CMYK, ctypes.byref(buf), ctypes.byref(size),
                        TJSAMP_420, 85, TJFLAG_PROGRESSIVE)
    assert rc == 0, "tjCompress2 failed"
    data = ctypes.string_at(buf, size.value)
    tj.tjFree(buf)
    tj.tjDestroy(handle)
    return data


def sof_and_adobe(data):
    """(sampling factors per component [(id, h, v)], Adobe APP14 transform or None)."""
    i, comps, transform = 2, None, None
    while i < len(data) and comps is None:
        marker, length = data[i + 1], int.from_bytes(data[i + 2 : i + 4], "big")
        if marker == 0xEE and data[i + 4 : i + 9] == b"Adobe":
            transform = data[i + 15]
        if marker in (0xC0, 0xC1, 0xC2):
            n = data[i + 9]
            comps = [(data[i + 10 + 3 * k], data[i + 11 + 3 * k] >> 4, data[i + 11 + 3 * k] & 15) for k in range(n)]
        i += 2 + length
    return comps, transform


def external_files(rng):
    """Writes the EXTERNAL files and checks their sampling factors and colour transform."""
    want = {
        "s440_37x29.jpg": ([(1, 1, 2), (2, 1, 1), (3, 1, 1)], None),
        "s411_53x21.jpg": ([(1, 4, 1), (2, 1, 1), (3, 1, 1)], None),
        "mixed_cb22_cr21_40x30.jpg": ([(1, 2, 2), (2, 1, 1), (3, 1, 2)], None),
        "ycck_s420_40x30.jpg": ([(1, 2, 2), (2, 1, 1), (3, 1, 1), (4, 2, 2)], 2),
    }
    for name, (w, h, how) in EXTERNAL.items():
        rgb = pattern(h, w, rng)
        if name.startswith("ycck"):
            k = np.clip(np.rint(np.linspace(0, 200, w))[None, :].repeat(h, 0), 0, 255).astype(np.uint8)
            data = turbojpeg_cmyk(np.dstack([255 - rgb, k]))
        else:
            args = how.split(" (")[0].split()[1:]
            data = cjpeg(Image.fromarray(rgb, "RGB"), args)
        assert sof_and_adobe(data) == want[name], (name, sof_and_adobe(data))
        (OUT / name).write_bytes(data)


def tool_versions():
    """cjpeg's banner and the Debian package versions of the external encoders."""
    banner = subprocess.run(["cjpeg", "-version"], capture_output=True, text=True).stderr.strip()

    def deb(pkg):
        out = subprocess.run(["dpkg-query", "-W", "-f", "${Version}", pkg], capture_output=True, text=True)
        return out.stdout.strip() or None

    return {"cjpeg": banner, "libjpeg-turbo-progs": deb("libjpeg-turbo-progs"), "libturbojpeg0": deb("libturbojpeg0")}


def pattern(h, w, rng):
    """Smooth colour ramps, hard-edged shapes and noise: chroma edges exercise upsampling."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 127.5 + 127.5 * np.sin(x / max(w, 1) * 6.3 + y / max(h, 1) * 2.0)
    g = 255.0 * (y / max(h - 1, 1))
    b = 255.0 * ((x + y) % 17 < 8)
    img = np.stack([r, g, b], axis=-1)
    # A saturated disc and a stripe: sharp chroma transitions.
    disc = (x - w * 0.6) ** 2 + (y - h * 0.4) ** 2 < (min(h, w) * 0.25) ** 2
    img[disc] = [250, 10, 40]
    img[:, (w // 5) : (w // 5 + 2)] = [10, 240, 20]
    img += rng.normal(0, 12, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def exif_with_orientation(value):
    exif = Image.Exif()
    exif[0x0112] = value
    return exif.tobytes()


def cases(rng):
    """(file name, image, save options)."""
    rgb = lambda h, w: Image.fromarray(pattern(h, w, rng), "RGB")  # noqa: E731
    yield "s444_64x48.jpg", rgb(48, 64), {"quality": 90, "subsampling": 0}
    yield "s422_64x48.jpg", rgb(48, 64), {"quality": 90, "subsampling": 1}
    yield "s420_64x48.jpg", rgb(48, 64), {"quality": 90, "subsampling": 2}
    yield "s420_q50_33x17.jpg", rgb(17, 33), {"quality": 50, "subsampling": 2}
    yield "s420_1x1.jpg", rgb(1, 1), {"quality": 90, "subsampling": 2}
    yield "s420_7x255.jpg", rgb(255, 7), {"quality": 80, "subsampling": 2}
    yield "s422_255x7.jpg", rgb(7, 255), {"quality": 80, "subsampling": 1}
    yield "s420_2x3.jpg", rgb(3, 2), {"quality": 95, "subsampling": 2}
    yield "s444_q100_31x23.jpg", rgb(23, 31), {"quality": 100, "subsampling": 0}
    yield "s420_q100_31x23.jpg", rgb(23, 31), {"quality": 100, "subsampling": 2}
    yield "s420_q5_40x40.jpg", rgb(40, 40), {"quality": 5, "subsampling": 2}
    yield "progressive_s420_50x38.jpg", rgb(38, 50), {"quality": 85, "progressive": True}
    yield "progressive_s444_50x38.jpg", rgb(38, 50), {
        "quality": 85,
        "progressive": True,
        "subsampling": 0,
    }
    yield "optimize_s420_48x40.jpg", rgb(40, 48), {"quality": 85, "optimize": True}
    yield "restart_blocks_s420_48x40.jpg", rgb(40, 48), {
        "quality": 85,
        "restart_marker_blocks": 3,
    }
    yield "restart_rows_s422_48x40.jpg", rgb(40, 48), {
        "quality": 85,
        "subsampling": 1,
        "restart_marker_rows": 1,
    }
    yield "keep_rgb_40x30.jpg", rgb(30, 40), {"quality": 90, "keep_rgb": True}
    gray = Image.fromarray(pattern(31, 45, rng)[..., 1], "L")
    yield "gray_45x31.jpg", gray, {"quality": 85}
    yield "gray_progressive_45x31.jpg", gray, {"quality": 85, "progressive": True}
    cmyk = np.concatenate([pattern(30, 40, rng), pattern(30, 40, rng)[..., :1]], axis=-1)
    yield "cmyk_40x30.jpg", Image.fromarray(cmyk, "CMYK"), {"quality": 90}
    yield "cmyk_progressive_40x30.jpg", Image.fromarray(cmyk, "CMYK"), {
        "quality": 90,
        "progressive": True,
    }
    oriented = rgb(23, 41)
    for v in range(1, 9):
        yield f"exif_orientation{v}_41x23.jpg", oriented, {
            "quality": 90,
            "exif": exif_with_orientation(v),
        }
    xmp = (
        b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF><rdf:Description '
        b'xmlns:tiff="http://ns.adobe.com/tiff/1.0/" tiff:Orientation="6"/></rdf:RDF></x:xmpmeta>'
    )
    yield "xmp_orientation6_41x23.jpg", oriented, {"quality": 90, "xmp": xmp}


def pixels(a, points):
    return {name: a[y, x].tolist() for name, (y, x) in points.items()}


def describe(path):
    """Pillow's decode, as `transformers.image_utils.load_image` does it."""
    with Image.open(path) as im:
        mode = im.mode
        im = ImageOps.exif_transpose(im)
        rgb = im.convert("RGB")
    a = np.asarray(rgb)
    h, w, _ = a.shape
    return {
        "file": path.name,
        "mode": mode,
        "height": h,
        "width": w,
        "sha256": hashlib.sha256(a.tobytes()).hexdigest(),
        # A few pixels [y, x] -> [r, g, b], to help when the hash differs.
        "pixels": pixels(a, {"0,0": (0, 0), "mid": (h // 2, w // 2), "last": (h - 1, w - 1)}),
        "row0": a[0, :8].tolist(),
    }


def rgb_sha256(path):
    with Image.open(path) as im:
        rgb = ImageOps.exif_transpose(im).convert("RGB")
    return hashlib.sha256(np.asarray(rgb).tobytes()).hexdigest()


def sha256_without_simd(paths):
    """The same decode with libjpeg-turbo's SIMD code switched off (`JSIMD_FORCENONE`).

    libjpeg-turbo's SIMD and C paths agree on valid data, but its SIMD IDCT saturates where the
    C IDCT wraps, so on out-of-range coefficients (corrupt data) Pillow's pixels depend on the
    CPU's SIMD. Our decoder is the C path; the manifest records both.
    """
    env = {**os.environ, "JSIMD_FORCENONE": "1"}
    cmd = [sys.executable, __file__, "--sha256", *map(str, paths)]
    return json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True).stdout)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--sha256":
        print(json.dumps([rgb_sha256(p) for p in sys.argv[2:]]))
        return
    if any(k.startswith("JSIMD_") for k in os.environ):
        sys.exit("unset the JSIMD_* variables: the reference is Pillow as it runs by default")
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    entries = []
    for name, img, opts in cases(rng):
        buf = io.BytesIO()
        img.save(buf, "JPEG", **opts)
        (OUT / name).write_bytes(buf.getvalue())
        entries.append({**describe(OUT / name), "made_by": "Pillow", "save": _jsonable(opts)})
    # Garbage in the entropy-coded data: libjpeg warns ("Corrupt JPEG data") and goes on,
    # Pillow ignores the warnings, so the damaged pixels are part of the reference.
    data = bytearray((OUT / "s420_64x48.jpg").read_bytes())
    sos = data.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(data[sos + 2 : sos + 4], "big")
    for i in range(start + 200, start + 240):
        if data[i] != 0xFF and data[i - 1] != 0xFF and data[i] ^ 0x5A != 0xFF:
            data[i] ^= 0x5A
    (OUT / "corrupt_scan_s420_64x48.jpg").write_bytes(bytes(data))
    entries.append({**describe(OUT / "corrupt_scan_s420_64x48.jpg"), "made_by": "Pillow, "
                    "then 40 bytes of its scan data XOR 0x5A (never making or breaking a marker)"})
    external_files(np.random.default_rng(SEED + 1))
    for name, (_, _, how) in EXTERNAL.items():
        entries.append({**describe(OUT / name), "made_by": how})
    for entry, c_path in zip(entries, sha256_without_simd([OUT / e["file"] for e in entries])):
        entry["sha256_without_simd"] = c_path
    manifest = {
        "generator": "scripts/reference/export_jpeg_fixtures.py",
        "seed": SEED,
        "decode": "Image.open + ImageOps.exif_transpose + convert('RGB') (transformers load_image)",
        "sha256_without_simd": "the same decode with JSIMD_FORCENONE=1 (libjpeg-turbo's C path)",
        "versions": {
            "python": platform.python_version(),
            "pillow": PIL.__version__,
            "libjpeg_turbo": features.version("libjpeg_turbo"),
            "numpy": np.__version__,
            "machine": platform.machine(),
            "external_encoders": tool_versions(),
        },
        "files": entries,
    }
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"{len(entries)} files, {total} bytes in {OUT}")


def _jsonable(opts):
    return {k: (v.hex() if isinstance(v, bytes) else v) for k, v in opts.items()}


if __name__ == "__main__":
    main()
