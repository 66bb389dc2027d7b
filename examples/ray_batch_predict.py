#!/usr/bin/env python3
"""Depth maps for a folder of images on a Ray cluster, with Ray Data and the depthkit package.

    python examples/ray_batch_predict.py --model depth-anything/Depth-Anything-V2-Small-hf \\
        --out depth/ --concurrency 4 --threads-per-actor 2 photos/

Ray Data reads the image paths, `map_batches` runs a depthkit predictor class (one model per
actor, `--concurrency` actors of `--threads-per-actor` CPUs each), and every actor writes
`<stem>.npy` and `<stem>.png` under --out with the names, bytes and atomic writes of
`depthkit predict` (images found in a folder keep their sub-folders; where two inputs would
share a name, both use their whole file name, `x.jpg.npy`). An image that fails is reported
with its message and the job goes on; the exit status is 1 if any failed, as the CLI's.
--skip-existing resumes a run: images whose two outputs exist are not done again.

Connects to the cluster in RAY_ADDRESS or --address (`auto`: the one started with `ray start`
on this machine); without either, Ray starts a local one for the run. Needs `pip install
./crates/depthkit-py "ray[data]"` on every node.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif"}


def scan(inputs: List[str], out: Path) -> List[Dict[str, str]]:
    """The images of the inputs and their output base names under `out`, as `depthkit predict`
    names them."""
    out_real = out.resolve()
    jobs = []
    for given in inputs:
        p = Path(given)
        if p.is_dir():
            for root, dirs, files in os.walk(p):
                dirs.sort()
                if Path(root).resolve() == out_real:
                    dirs.clear()  # never take our own outputs as inputs
                    continue
                for f in sorted(files):
                    path = Path(root) / f
                    if path.suffix.lower() in IMAGE_EXTENSIONS and path.is_file():
                        jobs.append({"path": str(path), "rel": str(path.parent.relative_to(p))})
        else:
            jobs.append({"path": str(p), "rel": "."})
    inputs_real = {str(Path(j["path"]).resolve()) for j in jobs}
    full = [False] * len(jobs)
    while True:
        owners: Dict[str, List[int]] = {}
        for i, j in enumerate(jobs):
            name = Path(j["path"]).name if full[i] else Path(j["path"]).stem
            base = out / j["rel"] / name
            for suffix in (".npy", ".png"):
                owners.setdefault(str(base) + suffix, []).append(i)
        clash = {
            i
            for target, who in owners.items()
            if len(who) > 1 or str(Path(target).resolve()) in inputs_real
            for i in who
            if not full[i]
        }
        if not clash:
            break
        for i in clash:
            full[i] = True
    for i, j in enumerate(jobs):
        name = Path(j["path"]).name if full[i] else Path(j["path"]).stem
        j["base"] = str(out / j["rel"] / name)
    return jobs


class DepthPredictor:
    """One depthkit model per Ray actor; `__call__` takes a batch of paths, writes their
    outputs and returns one status row per image."""

    def __init__(self, model: str, threads: int, overwrite: bool, skip_existing: bool):
        import depthkit

        self.model = depthkit.DepthAnything.from_pretrained(model, threads=threads)
        self.overwrite = overwrite
        self.skip_existing = skip_existing

    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        status, message, seconds = [], [], []
        for path, base in zip(batch["path"], batch["base"]):
            start = time.perf_counter()
            try:
                if self.skip_existing and all(
                    os.path.exists(base + s) for s in (".npy", ".png")
                ):
                    status.append("skipped")
                    message.append("")
                else:
                    Path(base).parent.mkdir(parents=True, exist_ok=True)
                    out = self.model.predict(str(path))
                    out.save(base, overwrite=self.overwrite or self.skip_existing)
                    status.append("ok")
                    message.append("")
            except Exception as e:  # reported per image; the job goes on
                status.append("error")
                message.append(f"{type(e).__name__}: {e}")
            seconds.append(time.perf_counter() - start)
        return {
            "path": batch["path"],
            "status": np.array(status, dtype=object),
            "message": np.array(message, dtype=object),
            "seconds": np.array(seconds),
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="+", help="image files or folders (searched recursively)")
    ap.add_argument("--model", default="depth-anything/Depth-Anything-V2-Small-hf",
                    help="hub id, model folder, .pth checkpoint or depthkit train run")
    ap.add_argument("--out", required=True, type=Path, help="output folder (created)")
    ap.add_argument("--address", default=os.environ.get("RAY_ADDRESS"),
                    help="Ray cluster address (default RAY_ADDRESS; none: a local cluster)")
    ap.add_argument("--concurrency", type=int, default=2, help="predictor actors (models)")
    ap.add_argument("--threads-per-actor", type=int, default=1,
                    help="CPU threads (and Ray CPUs) of each actor")
    ap.add_argument("--batch-size", type=int, default=4, help="images per map_batches call")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--overwrite", action="store_true",
                       help="replace existing outputs (only those depthkit wrote)")
    group.add_argument("--skip-existing", action="store_true",
                       help="skip images whose outputs exist (resume a run)")
    ap.add_argument("--report", type=Path, help="write one JSON line per image here")
    args = ap.parse_args()

    import ray

    jobs = scan(args.inputs, args.out)
    if not jobs:
        print(f"error: no images found in {', '.join(args.inputs)}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    ray.init(address=args.address, log_to_driver=False, logging_level="ERROR")
    nodes = sum(n["Alive"] for n in ray.nodes())
    cpus = ray.cluster_resources().get("CPU", 0)
    print(f"cluster: {nodes} node(s), {cpus:g} CPUs; {len(jobs)} image(s)", file=sys.stderr)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = sys.stderr.isatty()
    start = time.perf_counter()
    ds = ray.data.from_items(jobs).map_batches(
        DepthPredictor,
        fn_constructor_kwargs={
            "model": args.model,
            "threads": args.threads_per_actor,
            "overwrite": args.overwrite,
            "skip_existing": args.skip_existing,
        },
        concurrency=args.concurrency,
        num_cpus=args.threads_per_actor,
        batch_size=args.batch_size,
        batch_format="numpy",
    )
    rows = ds.take_all()
    elapsed = time.perf_counter() - start
    ray.shutdown()

    failed = [r for r in rows if r["status"] == "error"]
    for r in failed:
        print(f"error: {r['path']}: {r['message']}", file=sys.stderr)
    if args.report:
        with open(args.report, "w") as f:
            for r in rows:
                line = {"input": str(r["path"]), "status": str(r["status"]),
                        "seconds": round(float(r["seconds"]), 4)}
                if r["message"]:
                    line["message"] = str(r["message"])
                f.write(json.dumps(line) + "\n")
    done = sum(r["status"] == "ok" for r in rows)
    skipped = sum(r["status"] == "skipped" for r in rows)
    print(
        f"{done} image(s) written to {args.out} in {elapsed:.2f} s "
        f"({done / elapsed if elapsed > 0 else 0:.2f} images/s), {skipped} skipped, "
        f"{len(failed)} failed",
        file=sys.stderr,
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
