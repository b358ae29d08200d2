"""Real-time factor of the batch simulator (`avic sim flat`): simulated s / wall s. A benchmark,
not a test: it prints the measured numbers on one line and exits 0 whatever they are.

For each controller (AVIC and classical PBIC, side by side), with the scenario's IK method:
- build: ClosedLoop construction (scenario -> plant, sensor, F/T filter, controller, IK); run()
  then checks AVIC's gamma (stability.check_gamma) before its timed loop;
- rt: the scenario's full duration through avic_sim.simulator.run, timed by run() around its
  control-step loop only (RunLog.wall_time_s); the RunLog assembly after the loop is not in it.
The compiled kernels (avic_control/jit.py, loop.run_steps) are loaded (or, on a fresh machine,
compiled) once before anything is timed; that cost is printed as `jit`. Target (issue): rt >= 50x.

    .venv/bin/python bench/bench_sim.py [--scenario flat] [--ik dls] [--repeat 3]

--repeat N runs each controller N times and keeps the fastest loop (the machine is shared); the
build printed is the first one.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avic_control.loop import ClosedLoop  # noqa: E402
from avic_control.scenario import load_scenario  # noqa: E402
from avic_sim.simulator import run  # noqa: E402

TARGET = 50.0


def measure(scenario, controller: str, ik: str) -> tuple[float, float]:
    """(build s, real-time factor) of one full run."""
    start = time.perf_counter()
    loop = ClosedLoop(scenario, controller, ik)
    build = time.perf_counter() - start
    log = run(scenario, controller, ik, progress=False, loop=loop)
    return build, float(log.t[-1] - log.t[0]) / log.wall_time_s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--ik", default="dls", choices=("dls", "dls-sa"))
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    start = time.perf_counter()
    run(scenario, "classical", args.ik, duration=0.01, progress=False)  # load/compile the kernels once
    jit = time.perf_counter() - start
    parts = []
    for controller in ("avic", "classical"):
        runs = [measure(scenario, controller, args.ik) for _ in range(max(args.repeat, 1))]
        build, rtf = runs[0][0], max(r[1] for r in runs)  # the first build: stability models are cached
        parts.append(f"{controller} rt {rtf:.1f}x (build {build:.2f} s)")
    print(f"{args.scenario}/{args.ik} {scenario.duration_s:g} s: " + " | ".join(parts)
          + f" | jit {jit:.2f} s | target rt >= {TARGET:g}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
