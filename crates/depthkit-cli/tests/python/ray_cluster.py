"""Runs a command against a real two-node Ray cluster on this machine, on loopback only.

    unshare --net python ray_cluster.py TEMP_DIR -- COMMAND...

Ray announces the node's own network address, never 127.0.0.1, where the machine has one, so
the cluster runs in a network namespace of its own (made by `unshare --net`) in which loopback
is the only interface: nothing it opens can be reached from outside, and it cannot reach out.
Starts a head node and a second node (one CPU each), waits until both are alive, runs COMMAND
with RAY_ADDRESS set, then stops every Ray process it started, whatever happened, and exits
with COMMAND's status. Each step has a time limit.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

PORT = 46379
NODE = ["--num-cpus", "1", "--object-store-memory", "150000000", "--disable-usage-stats"]


def ray(*args: str, timeout: float = 120) -> None:
    exe = Path(sys.executable).with_name("ray")
    subprocess.run([str(exe), *args], check=True, timeout=timeout,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def alive_nodes(address: str) -> int:
    code = (
        "import ray; ray.init(address=%r, logging_level='ERROR', log_to_driver=False); "
        "print(sum(n['Alive'] for n in ray.nodes()))" % address
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    return int(out.stdout.strip().splitlines()[-1])


def main() -> int:
    temp, sep, *command = sys.argv[1:]
    assert sep == "--" and command, __doc__
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True, timeout=30)
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    address = f"127.0.0.1:{PORT}"
    try:
        ray("start", "--head", "--port", str(PORT), "--include-dashboard", "false",
            "--temp-dir", temp, *NODE)
        ray("start", "--address", address, *NODE)
        deadline = time.monotonic() + 60
        while (n := alive_nodes(address)) < 2:
            if time.monotonic() > deadline:
                print(f"ray_cluster: only {n} node(s) alive after 60 s", file=sys.stderr)
                return 3
            time.sleep(1)
        env = dict(os.environ, RAY_ADDRESS=address)
        return subprocess.run(command, env=env, timeout=400).returncode
    except subprocess.CalledProcessError as e:
        print(f"ray_cluster: {e.cmd} failed: {e.stderr}", file=sys.stderr)
        return 3
    finally:
        try:
            ray("stop", "--force", timeout=60)
        except Exception as e:  # the namespace's processes are killed by the test anyway
            print(f"ray_cluster: ray stop: {e}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
