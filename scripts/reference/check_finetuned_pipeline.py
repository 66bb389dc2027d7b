#!/usr/bin/env python3
"""Run transformers' depth-estimation pipeline on a model folder that `depthkit train --model`
wrote (RUN/best) and compare its `predicted_depth` with depthkit's prediction of the same image.

    check_finetuned_pipeline.py MODEL_DIR IMAGE DEPTHKIT.npy

Prints one JSON object: the shapes, the largest difference relative to the largest value, and
the median per-pixel relative difference; exits 1 if the shapes differ. Used by
`crates/depthkit-cli/tests/finetune_cli.rs` when DEPTHKIT_REFERENCE_PYTHON names a Python with
torch and transformers (the reference environment).
"""

import json
import sys

import numpy as np
import torch
import transformers
from PIL import Image
from transformers import pipeline


def main() -> int:
    model_dir, image, ours_path = sys.argv[1:4]
    torch.set_num_threads(1)
    transformers.utils.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    pipe = pipeline("depth-estimation", model=model_dir, device="cpu")
    theirs = pipe(Image.open(image))["predicted_depth"].squeeze().numpy().astype(np.float64)
    ours = np.load(ours_path).astype(np.float64).squeeze()
    out = {"pipeline_shape": list(theirs.shape), "depthkit_shape": list(ours.shape),
           "transformers": transformers.__version__, "torch": torch.__version__}
    if theirs.shape != ours.shape:
        print(json.dumps(out))
        return 1
    out["max_rel"] = float(np.abs(theirs - ours).max() / np.abs(theirs).max())
    out["median_rel"] = float(np.median(np.abs(theirs - ours) / np.maximum(np.abs(theirs), 1e-12)))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
