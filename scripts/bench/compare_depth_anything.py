#!/usr/bin/env python3
"""Time depthkit against PyTorch (transformers), ONNX Runtime and OpenVINO on the same Depth Anything
V2 model, interleaved, in one run.

    python scripts/bench/compare_depth_anything.py --model DIR [--sizes 518x686,518x518]
        [--runs 10] [--threads 2] [--rounds 2] [--image FILE] [--dtypes fp32,bf16]
        [--engines depthkit,pytorch,onnxruntime,openvino] [--onnx-dir DIR]

DIR is a model directory both sides can load (e.g. one written by
``scripts/reference/bench_torch.py --make-random-model small --out DIR``). For ONNX Runtime and
OpenVINO the same model is exported once per size to ONNX (``scripts/bench/onnx_engines.py
export``: ``torch.onnx.export``, opset 17, static shape 1×3×H×W) into ``--onnx-dir`` (default:
DIR/onnx), unless the file is there already; both engines run only the fp32 forward (OpenVINO
with an f32 inference-precision hint and the latency hint, ONNX Runtime with intra-op threads =
``--threads``). Each round runs every engine once per case (``depthkit bench --json``, release
build: target/release/depthkit; ``scripts/reference/bench_torch.py --json``;
``onnx_engines.py bench --json``), the engines' order rotating from round to round; the table
reports the median of the per-round medians and the ratio depthkit / each other engine (below 1
= depthkit faster). ``--python`` must have torch and transformers, and onnxruntime and openvino
for those engines.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    line = [l for l in out.splitlines() if l.strip().startswith("{")][-1]
    return json.loads(line)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--sizes", default="518x686")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--image", help="also time the whole predict path on this image")
    ap.add_argument("--depthkit", default=os.path.join(ROOT, "target/release/depthkit"))
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--dtypes", default="fp32",
                    help="comma-separated: fp32 and/or bf16 (depthkit --dtype bf16 vs PyTorch CPU autocast)")
    ap.add_argument("--engines", default="depthkit,pytorch",
                    help="comma-separated: depthkit, pytorch, onnxruntime, openvino (the last two: fp32 forward only)")
    ap.add_argument("--onnx-dir", help="where the exported ONNX files go (default: MODEL/onnx)")
    args = ap.parse_args()
    engines = args.engines.split(",")
    unknown = set(engines) - {"depthkit", "pytorch", "onnxruntime", "openvino"}
    if unknown or "depthkit" not in engines:
        ap.error(f"--engines: depthkit and any of pytorch, onnxruntime, openvino (got {args.engines})")
    onnx_dir = args.onnx_dir or os.path.join(args.model, "onnx")
    onnx_engines = os.path.join(ROOT, "scripts/bench/onnx_engines.py")

    def onnx_file(size):
        path = os.path.join(onnx_dir, f"model_{size}.onnx")
        if not os.path.exists(path):
            subprocess.run([args.python, onnx_engines, "export", "--model", args.model, "--onnx", path,
                            "--size", size, "--threads", str(args.threads)], check=True)
        return path

    dtypes = args.dtypes.split(",")
    cases = [("forward", s, d) for d in dtypes for s in args.sizes.split(",")]
    if args.image:
        cases += [("predict", args.image, d) for d in dtypes]
    results = {c: {e: [] for e in engines} for c in cases}
    common = ["--runs", str(args.runs), "--warmup", str(args.warmup), "--threads", str(args.threads), "--json"]
    onnx = {what: onnx_file(what) for kind, what, dtype in cases
            if kind == "forward" and dtype == "fp32" and {"onnxruntime", "openvino"} & set(engines)}

    def run_engine(engine, kind, what, dtype):
        extra = ["--size", what] if kind == "forward" else ["--image", what]
        if engine == "depthkit":
            dk_dtype = "f32" if dtype == "fp32" else "bf16"
            return run_json([args.depthkit, "bench", "--model", args.model, "--device", "cpu", "--dtype", dk_dtype]
                            + extra + common)
        if engine == "pytorch":
            return run_json([args.python, os.path.join(ROOT, "scripts/reference/bench_torch.py"), "--model",
                             args.model, "--dtype", dtype] + extra + common)
        if kind != "forward" or dtype != "fp32":
            return None
        return run_json([args.python, onnx_engines, "bench", "--engine", engine, "--onnx", onnx[what]]
                        + extra + common)

    for r in range(args.rounds):
        order = engines[r % len(engines):] + engines[:r % len(engines)]
        for kind, what, dtype in cases:
            for engine in order:
                res = run_engine(engine, kind, what, dtype)
                if res is not None:
                    results[(kind, what, dtype)][engine].append(res["median_ms"])
    names = {"depthkit": "depthkit", "pytorch": "PyTorch", "onnxruntime": "ONNX Runtime", "openvino": "OpenVINO"}
    others = [e for e in engines if e != "depthkit"]
    head = ["workload", "dtype"] + [f"{names[e]} median ms" for e in engines] + [f"depthkit / {names[e]}" for e in others]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for (kind, what, dtype), r in results.items():
        med = {e: statistics.median(v) if v else None for e, v in r.items()}
        label = "fp32" if dtype == "fp32" else "bf16 (PyTorch: autocast)"
        cells = [f"{kind} {what} ({args.threads} threads)", label]
        cells += [f"{med[e]:.1f}" if med[e] else "–" for e in engines]
        cells += [f"{med['depthkit'] / med[e]:.2f}" if med[e] else "–" for e in others]
        print("| " + " | ".join(cells) + " |")
    per_round = {f"{k[0]} {k[1]} {k[2]}": v for k, v in results.items()}
    print("per-round medians (ms):", json.dumps(per_round), file=sys.stderr)


if __name__ == "__main__":
    main()
