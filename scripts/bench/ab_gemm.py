#!/usr/bin/env python3
"""Interleaved A/B of kernel-bench binaries (``cargo bench -p depthkit-kernels --bench gemm``).

    python scripts/bench/ab_gemm.py --rounds 5 [--threads 1] [--args "model avx512 avx2"] \\
        NAME=PATH[:ENV=VALUE:...] NAME=PATH ...

Each round runs every binary once (the order rotating from round to round) with the bench
arguments ``--args`` and ``RAYON_NUM_THREADS=--threads``, plus the binary's own environment
(``old=/tmp/gemm:DEPTHKIT_GEMM_BLOCKING=256,224,2048,fixed``), and reads its table lines
(``shape  ms  GFLOP/s  % peak``; rows of the "as the model runs it" table
prefixed "as run:"). Add ``best`` to ``--args`` for each round's fastest call of each kernel. The report gives, per kernel family and shape, the median ms
and median % of peak of each binary over the rounds, and the ratio of each binary's median to
the first one's. With one thread the bench times the thread's CPU time, which other
processes on a shared machine do not inflate (their cache traffic still does: quote medians).
"""

import argparse
import os
import re
import statistics
import subprocess
import sys

ROW = re.compile(r"^(\S.*?)\s{2,}([\d.]+)\s+([\d.]+)\s+(\d+)%$")
FAMILY = re.compile(r"^(\S+) \(FMA peak ([\d.]+) GFLOP/s")


def run_once(path, env_extra, args, threads):
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), **env_extra)
    out = subprocess.run([path, *args], env=env, capture_output=True, text=True, check=True).stdout
    rows, family, table = {}, None, ""
    for line in out.splitlines():
        m = FAMILY.match(line)
        if m:
            family = m.group(1)
            table = "as run: " if "as the model runs it" in line else ""
            rows[(family, table + "FMA peak GFLOP/s")] = (float(m.group(2)), 100.0)
            continue
        m = ROW.match(line.strip())
        if m and family:
            rows[(family, table + m.group(1).strip())] = (float(m.group(2)), float(m.group(4)))
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--args", default="model avx512 avx2")
    p.add_argument("binaries", nargs="+", help="NAME=PATH[:ENV=VALUE:...]")
    a = p.parse_args()
    bins = []
    for spec in a.binaries:
        name, rest = spec.split("=", 1)
        path, *envs = rest.split(":")
        env = dict(e.split("=", 1) for e in envs if e)
        bins.append((name, path, env))
    results = {name: [] for name, _, _ in bins}
    for r in range(a.rounds):
        order = bins[r % len(bins):] + bins[: r % len(bins)]
        for name, path, env in order:
            results[name].append(run_once(path, env, a.args.split(), a.threads))
        print(f"round {r + 1} done", file=sys.stderr)
    keys = list(results[bins[0][0]][0].keys())
    names = [n for n, _, _ in bins]
    head = f"{'family / shape':<44}" + "".join(f"{n + ' ms':>12}{'%':>5}" for n in names)
    head += "".join(f"{n + '/' + names[0]:>14}" for n in names[1:])
    print(f"{a.rounds} rounds, {a.threads} thread(s), medians; bench args: {a.args}")
    print(head)
    for key in keys:
        meds = []
        for n in names:
            vals = [res[key] for res in results[n] if key in res]
            if not vals:
                meds.append(None)
                continue
            meds.append((statistics.median(v[0] for v in vals), statistics.median(v[1] for v in vals)))
        if meds[0] is None:
            continue
        line = f"{key[0] + ' ' + key[1]:<44}"
        line += "".join(f"{m[0]:>12.2f}{m[1]:>4.0f}%" if m else f"{'-':>17}" for m in meds)
        line += "".join(f"{m[0] / meds[0][0]:>14.3f}" if m else f"{'-':>14}" for m in meds[1:])
        print(line)


if __name__ == "__main__":
    main()
