"""`avic sweep` wall time: the embedded local cluster against a loopback `dask scheduler` with
two `dask worker` processes, the same grid side by side in one run. A benchmark, not a test:
it prints the measured numbers and exits 0 whatever they are.

The grid is POINTS values of gamma (0.02-0.14, all stable) on the scenario; each mode starts
from an empty table and its own workers (so both pay the workers' start-up and numba cache
load), and the 1,000-point wall time is extrapolated from the per-point rate after start-up.
Targets (issue 9): a 1,000-point flat sweep <= 60 s on the local cluster; the distributed one
within 1.3x of it.

    .venv/bin/python bench/bench_sweep.py [--scenario flat] [--points 24]
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dask.distributed import Client  # noqa: E402

from avic_sim.sweep import Sweep, execute, parse_axis  # noqa: E402

DASK = Path(sys.executable).with_name("dask")
LOOPBACK = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]


def timed(sweep: Sweep, **kw) -> tuple[float, float]:
    """(wall s of the sweep, mean run s of a point on its worker)."""
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        rows = execute(sweep, Path(out), progress=False, **kw)
        wall = time.perf_counter() - t0
    return wall, sum(r["wall_s"] for r in rows) / len(rows)


def distributed(sweep: Sweep) -> tuple[float, float]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--port", str(port), *LOOPBACK],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs += [subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--nworkers", "1", *LOOPBACK],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
        for _ in range(120):
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(2, timeout=60)
                break
            except OSError:
                time.sleep(0.5)
        return timed(sweep, scheduler=address)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--points", type=int, default=24)
    args = ap.parse_args()
    sweep = Sweep(args.scenario, (parse_axis(f"gamma=0.02:0.14:{args.points}"),))
    local = timed(sweep, workers=2)
    remote = distributed(sweep)
    print(f"sweep of {args.points} points ({args.scenario}), 2 workers each:")
    for name, (wall, point) in (("local cluster", local), ("scheduler + 2 workers", remote)):
        print(f"  {name:22s} wall {wall:6.1f} s, {point:.2f} s a point on a worker, "
              f"1000 points ~{1000 * point / 2:.0f} s (target 60 s)")
    print(f"  distributed / local: {remote[0] / local[0]:.2f}x (target <= 1.3x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
