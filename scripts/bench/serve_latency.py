#!/usr/bin/env python3
"""One image's latency through `depthkit serve` (HTTP on loopback) against `depthkit predict`.

Starts `depthkit serve --port 0` on the model, then interleaves rounds of: `depthkit predict`
on R copies of the image (its own "ms per image" line: decode, network, the .npy and .png
written) and R sequential `POST /v1/depth` requests on one keep-alive connection (decode,
network, the .npy encoded and sent). Prints the medians over the rounds and their ratio, and
the server's Server-Timing split of the last request.

    python3 scripts/bench/serve_latency.py --model DIR --image photo.png
        [--depthkit target/release/depthkit] [--rounds 5] [--per-round 10] [--threads N]

Plain Python 3 (standard library only).
"""

import argparse
import http.client
import os
import re
import shutil
import statistics
import subprocess
import tempfile
import threading
import time


def start_server(binary, model, threads):
    cmd = [binary, "serve", "--model", model, "--port", "0"]
    if threads:
        cmd += ["--threads", str(threads)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    addr = None
    ready = threading.Event()

    def drain():
        nonlocal addr
        for line in proc.stderr:
            m = re.search(r"listening on http://(\S+)", line)
            if m:
                addr = m.group(1)
            if "ready" in line:
                ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(120):
        proc.kill()
        raise SystemExit("the server did not become ready")
    return proc, addr


def predict_ms(binary, model, folder, out, threads):
    shutil.rmtree(out, ignore_errors=True)
    cmd = [binary, "predict", "-q", "--model", model, "--out", out, folder]
    if threads:
        cmd += ["--threads", str(threads)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    m = re.search(r"\((\d+) ms per image", res.stderr)
    return float(m.group(1))


def serve_ms(addr, body, n):
    host, port = addr.rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port))
    times, timing = [], ""
    for _ in range(n):
        t = time.perf_counter()
        conn.request("POST", "/v1/depth", body=body, headers={"Content-Type": "image/png"})
        r = conn.getresponse()
        r.read()
        times.append((time.perf_counter() - t) * 1000)
        assert r.status == 200, r.status
        timing = r.getheader("Server-Timing")
    conn.close()
    return statistics.median(times), timing


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--depthkit", default="target/release/depthkit")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--per-round", type=int, default=10)
    ap.add_argument("--threads", type=int)
    a = ap.parse_args()
    body = open(a.image, "rb").read()
    ext = os.path.splitext(a.image)[1]
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "in")
        os.makedirs(folder)
        for i in range(a.per_round):
            shutil.copy(a.image, os.path.join(folder, f"img{i}{ext}"))
        proc, addr = start_server(a.depthkit, a.model, a.threads)
        try:
            serve_ms(addr, body, 2)  # warm-up
            p, s, timing = [], [], ""
            for _ in range(a.rounds):
                p.append(predict_ms(a.depthkit, a.model, folder, os.path.join(tmp, "out"), a.threads))
                ms, timing = serve_ms(addr, body, a.per_round)
                s.append(ms)
        finally:
            proc.terminate()
            proc.wait(30)
    mp, ms = statistics.median(p), statistics.median(s)
    print(f"predict: {mp:.1f} ms per image (median of {a.rounds} rounds of {a.per_round})")
    print(f"serve:   {ms:.1f} ms per request (median of {a.rounds} rounds' medians)")
    print(f"serve / predict: {ms / mp:.3f}")
    print(f"last Server-Timing: {timing}")


if __name__ == "__main__":
    main()
