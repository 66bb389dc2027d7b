#!/usr/bin/env python3
"""Depth Anything V2 through ONNX: export with torch.onnx, time with ONNX Runtime or OpenVINO.

    python scripts/bench/onnx_engines.py export --model DIR --onnx FILE [--size 518x686]
    python scripts/bench/onnx_engines.py bench --engine onnxruntime|openvino --onnx FILE
        [--size 518x686] [--runs 10] [--warmup 2] [--threads 2] [--json]

``export`` writes the transformers model in DIR (e.g. the random-weight one of
``scripts/reference/bench_torch.py --make-random-model small``) as ONNX, opset 17, with the static
input shape 1×3×H×W (``pixel_values`` → ``predicted_depth``), and checks both engines against
PyTorch on the benchmark's input (max |Δ| / max |PyTorch|, printed). ``bench`` times one
``run``/``infer`` call per iteration on the same seeded input as ``bench_torch.py`` (seed 0):

* ONNX Runtime: CPU execution provider, all graph optimisations, ``intra_op_num_threads`` =
  ``--threads``, one inter-op thread, sequential execution.
* OpenVINO: the ONNX file read by ``Core.read_model``, compiled for ``CPU`` with
  ``INFERENCE_PRECISION_HINT=f32`` (no bf16 on CPUs that have it), ``PERFORMANCE_HINT=LATENCY``
  and ``INFERENCE_NUM_THREADS`` = ``--threads``.

Times are wall-clock milliseconds per call (``time.perf_counter``); ``--json`` prints the fields
of ``bench_torch.py --json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

INPUT_SEED = 0  # as scripts/reference/bench_torch.py


def parse_size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def bench_input(h: int, w: int) -> np.ndarray:
    import torch

    g = torch.Generator().manual_seed(INPUT_SEED)
    return torch.randn(1, 3, h, w, generator=g).numpy()


def ort_session(onnx: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(onnx), so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return lambda x: sess.run(None, {name: x})[0]


def openvino_model(onnx: Path, threads: int):
    import openvino as ov

    core = ov.Core()
    config = {
        "INFERENCE_PRECISION_HINT": "f32",
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": str(threads),
    }
    compiled = core.compile_model(core.read_model(str(onnx)), "CPU", config)
    request = compiled.create_infer_request()

    def call(x):
        request.infer({0: x})
        return request.get_output_tensor(0).data

    return call


ENGINES = {"onnxruntime": ort_session, "openvino": openvino_model}


def export(args: argparse.Namespace) -> int:
    import torch
    import transformers
    from transformers import DepthAnythingForDepthEstimation

    transformers.utils.logging.set_verbosity_error()
    model = DepthAnythingForDepthEstimation.from_pretrained(args.model).eval()

    class Depth(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, pixel_values):
            return self.m(pixel_values=pixel_values).predicted_depth

    h, w = args.size
    x = torch.from_numpy(bench_input(h, w))
    net = Depth(model).eval()
    args.onnx.parent.mkdir(parents=True, exist_ok=True)
    with torch.inference_mode():
        ref = net(x).numpy()
    # The TorchScript-based exporter (static shapes, opset 17 as asked); the dynamo exporter
    # is the fallback where that one is gone.
    try:
        torch.onnx.export(net, (x,), str(args.onnx), opset_version=17, input_names=["pixel_values"],
                          output_names=["predicted_depth"], dynamo=False)
    except Exception as e:  # noqa: BLE001 - report and fall back
        print(f"TorchScript export failed ({e}); using the dynamo exporter", file=sys.stderr)
        torch.onnx.export(net, (x,), str(args.onnx), opset_version=17, input_names=["pixel_values"],
                          output_names=["predicted_depth"], dynamo=True, external_data=False)
    scale = float(np.abs(ref).max())
    for name, make in ENGINES.items():
        out = make(args.onnx, args.threads)(x.numpy())
        rel = float(np.abs(np.asarray(out).reshape(ref.shape) - ref).max()) / scale
        print(f"{name}: max |Δ| / max |PyTorch| = {rel:.2e}")
    print(f"wrote {args.onnx} (opset 17, input 1×3×{h}×{w})")
    return 0


def bench(args: argparse.Namespace) -> int:
    h, w = args.size
    x = bench_input(h, w)
    call = ENGINES[args.engine](args.onnx, args.threads)
    for _ in range(args.warmup):
        call(x)
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        call(x)
        times.append((time.perf_counter() - t0) * 1e3)
    result = {
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "max_ms": max(times),
        "runs": args.runs,
        "size": f"{h}x{w}",
        "threads": args.threads,
        "dtype": "fp32",
        "engine": args.engine,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.engine} {result['size']} threads={args.threads}: median {result['median_ms']:.2f} ms, "
              f"min {result['min_ms']:.2f} ms, max {result['max_ms']:.2f} ms")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["export", "bench"])
    ap.add_argument("--model", type=Path, help="model directory (export)")
    ap.add_argument("--onnx", type=Path, required=True)
    ap.add_argument("--engine", choices=sorted(ENGINES), default="onnxruntime")
    ap.add_argument("--size", type=parse_size, default=(518, 686))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.mode == "export":
        if args.model is None:
            ap.error("export needs --model DIR")
        return export(args)
    return bench(args)


if __name__ == "__main__":
    sys.exit(main())
