#!/usr/bin/env python3
"""What each disparity head of a stereo run (`depthkit train --supervision stereo`) learnt:
for every scale, the left disparity's spread and its held-out AbsRel (no alignment, as
`depthkit eval --align none` scores the full-resolution one), and each decoder stage's mean
output and share of positive outputs (a stage whose ReLUs are dead gives its head a constant).

    /work/pyref/bin/python scripts/dev/stereo_scales.py RUN_DIR TEST_ROOT [--checkpoint best]

RUN_DIR is the run folder (its run.json gives the widths, --max-disp, the rig and the training
size; ResNet18 only); TEST_ROOT holds val/ (as `depthkit synth --split val` writes it). The
network is scripts/reference/export_stereo_step.py's PyTorch copy, in evaluation mode; each
image is resized bilinearly to the training size (depthkit's loader resizes with its own
filter; on the proof run's data scale 0 matched `eval` to 1e-4), each scale's disparity
bilinearly to the image, depth `Z = (fx / rig_width) · B / d`, valid pixels in [0.6, 350] m.
Needs torch, torchvision, safetensors, numpy and Pillow. Used for docs/self-supervised.md's
proof run."""
import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reference"))
import export_stereo_step as es  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("test")
    ap.add_argument("--checkpoint", default="best")
    a = ap.parse_args()
    cfg = json.loads(Path(a.run, "run.json").read_text())["config"]
    st, model = cfg["stereo"], cfg["model"]
    if model["encoder"] != "resnet18":
        sys.exit(f"only resnet18 runs, not {model['encoder']}")
    ws = model["width_scale"]
    es.WIDTHS = [w // ws for w in (1024, 512, 256, 128, 64)]
    es.MAX_DISP, es.SCALES = st["max_disp"], st["scales"]
    es.DECODER_ELU = st.get("decoder_elu", False)
    net = es.DisparityUNet().float()
    sd = load_file(str(Path(a.run, a.checkpoint, "weights.safetensors")))
    missing, unexpected = net.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        sys.exit(f"checkpoint does not fit: missing {missing}, unexpected {unexpected}")
    net.eval()
    k = st["fx"] / st["rig_width"] * st["baseline_m"]
    side = cfg["img_size"]
    files = sorted(glob.glob(f"{a.test}/val/**/*.png", recursive=True))
    if not files:
        sys.exit(f"no images below {a.test}/val")
    absrel = np.zeros((es.SCALES, len(files)))
    spread = np.zeros((es.SCALES, len(files)))
    act = []
    for j, f in enumerate(files):
        im = Image.open(f).convert("RGB").resize((side, side), Image.BILINEAR)
        x = torch.from_numpy(np.asarray(im, np.float32) / 255).permute(2, 0, 1)[None]
        gt = np.load(f[:-4] + "_depth.npy")[..., 0]
        ok = (np.load(f[:-4] + "_depth_mask.npy") > 0) & (gt >= 0.6) & (gt <= 350)
        with torch.no_grad():
            disps = net(x)
        act.append([(o.mean().item(), (o > 0).float().mean().item()) for o in net.stage_outputs])
        for s, d in enumerate(disps):
            spread[s, j] = d[0, 0].std().item()
            d = F.interpolate(d[:, :1], size=gt.shape, mode="bilinear", align_corners=False)
            z = k / np.maximum(d[0, 0].numpy(), 1e-9)
            absrel[s, j] = np.mean(np.abs(z[ok] - gt[ok]) / gt[ok])
    for i, (mean, pos) in enumerate(np.mean(act, axis=0)):
        print(f"decoder stage {i}: mean output {mean:.4g}, {100 * pos:.1f} % of outputs positive")
    for s in range(es.SCALES):
        print(
            f"scale {s} (1/{2 ** s}): held-out AbsRel {absrel[s].mean():.4f}, "
            f"disparity std within an image {spread[s].mean():.4f} (mean over {len(files)} images)"
        )


if __name__ == "__main__":
    main()
