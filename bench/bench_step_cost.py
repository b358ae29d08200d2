"""Where a step of the composed hardware chain goes: its CPU per step by node and stage, beside
the batch loop's compiled step (the floor), in one run.

    .venv/bin/python bench/bench_step_cost.py [--duration 10] [--rate 1000] [--scenario flat]
        [--repeat 1] [--keep DIR]

Runs `scripts/run_hw.sh SCENARIO --emulate --composed --timing free-run` (bench_rates.run_hw:
drive_emulator with 3 EPOS4s and the Net F/T, the recorder at nice 10; servo_bridge's command
watchdog at WATCHDOG_S, so that a step the tracer slows does not end the run) twice per repeat,
alternating: once as it is, once with control_chain started under bench/stage_trace.py (a venv
whose control_chain runs through it). Over the stepping window (drives enabled -> the bridge's
`done`), /proc gives each process's CPU per step (bench/procstat.py: by thread kind); the traced
run gives control_chain's Python thread CPU split into cells (node, stage):
- model: avic_control (the controller, F/T chain, IK, their compiled kernels) and avic_sim's;
- messages: building ROS messages (avic_ros.messages, the message classes' __init__);
- bus: in-process delivery (avic_ros.intra_process, delivery); DDS out: the copies for other
  processes (IntraProcessBus.flush, rclpy Publisher.publish, CDR serialization);
- recording: avic_sim.recording in the chain's process; CAN: the drive protocols and the bus
  (avic_hw_bridge.drives, udp_can, python-can); F/T source; bridge: the rest of avic_hw_bridge;
- node: the node modules' own code; ros kit: the rest of avic_ros;
- C and unwrapped: the chain's CPU on /proc (as it is) less the cells: rclpy's executor and C
  code called from unwrapped code, and Fast DDS's own threads (shown apart by thread kind).
A cell's node is the node module the call was made for (stage_trace.py). The tracer's cost per
wrapped call, measured in the chain's process at its start, is taken off each cell (its calls
times that); the traced total less the untraced one is printed beside that estimate. Floor: avic_sim.simulator.run of the same
scenario and rate in this process (loop.run_steps: the same kernels, no ROS), CPU per step.
Prints the tables and exits 0 whatever the numbers are (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_rates import run_hw  # noqa: E402

from avic_control.scenario import load_scenario, rate_override  # noqa: E402
from avic_sim.simulator import run  # noqa: E402

WATCHDOG_S = 0.5
STAGE_ORDER = ("model", "messages", "bus", "DDS out", "recording", "CAN", "F/T source", "bridge", "node", "ros kit")


def traced_venv(venv: Path, into: Path, wrapper: Path = ROOT / "bench" / "stage_trace.py") -> Path:
    """A venv that is `venv` but for bin/control_chain, which runs under `wrapper` (a bench
    helper taking MODULE args...: stage_trace.py, cycle_trace.py)."""
    (into / "bin").mkdir(parents=True)
    for item in (venv / "bin").iterdir():
        if item.name != "control_chain":
            (into / "bin" / item.name).symlink_to(item)
    for name in ("lib", "lib64", "include"):
        if (venv / name).exists():
            (into / name).symlink_to(venv / name)
    for name in ("pyvenv.cfg", ".avic-requirements"):
        if (venv / name).exists():
            shutil.copy(venv / name, into / name)
    chain = into / "bin" / "control_chain"
    chain.write_text(f'#!/bin/sh\nexec "{venv}/bin/python" "{wrapper}" avic_bringup.control_chain "$@"\n')
    chain.chmod(0o755)
    return into


def run_traced(args, out: Path, venv: Path) -> dict:
    trace = out / "stage.json"
    env = dict(os.environ, AVIC_VENV=str(venv), AVIC_STAGE_OUT=str(trace))

    def mark(pids):
        os.kill(pids["control_chain"], signal.SIGUSR2)

    res = run_hw(args.scenario, args.duration, args.rate, out, on_running=mark, on_done=mark, env=env,
                 extra=args.extra)
    time.sleep(0.2)
    marks = json.loads(trace.read_text())["marks"]
    first, second = ({(n, s): (v, c) for n, s, v, c in m["cells"]} for m in marks[:2])
    steps, over = max(res["recording"]["steps"], 1), marks[1]["overhead_ns"]
    res["overhead_ms"] = sum(c - first.get(key, (0, 0))[1] for key, (_, c) in second.items()) * over * 1e-6 / steps
    res["cells"] = {key: max((v - first.get(key, (0, 0))[0]) - (c - first.get(key, (0, 0))[1]) * over, 0) * 1e-6 / steps
                    for key, (v, c) in second.items()}
    return res


def floor_ms(scenario, rate: float) -> float:
    """CPU per step of the batch loop (the same kernels, no ROS) at this rate."""
    run(scenario, "avic", "dls", duration=0.05, progress=False)   # kernels loaded
    t0 = time.thread_time()
    log = run(scenario, "avic", "dls", progress=False)
    return (time.thread_time() - t0) * 1e3 / max(len(log.t), 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of free-run per run (default 10)")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--repeat", type=int, default=1, help="traced/untraced pairs (default 1)")
    ap.add_argument("--keep", metavar="DIR", help="keep logs and recordings in DIR")
    args = ap.parse_args(argv)
    if args.duration <= 1 or args.rate <= 0 or args.repeat < 1:
        ap.error("--duration > 1, --rate > 0, --repeat >= 1")
    scenario = load_scenario(args.scenario, rate_override(args.rate))
    tmp = tempfile.TemporaryDirectory()
    out = Path(args.keep or tmp.name)
    params = Path(tmp.name) / "watchdog.yaml"
    params.write_text(f"servo_bridge:\n  ros__parameters:\n    command_timeout_s: {WATCHDOG_S}\n")
    args.extra = ("--params-file", str(params))
    venv = traced_venv(Path(os.environ.get("AVIC_VENV", ROOT / ".venv")), Path(tmp.name) / "venv")
    plain, traced = [], []
    try:
        for i in range(args.repeat):
            for arm in ("plain", "traced"):
                (out / f"{arm}{i}").mkdir(parents=True, exist_ok=True)
            plain.append(run_hw(args.scenario, args.duration, args.rate, out / f"plain{i}", extra=args.extra))
            traced.append(run_traced(args, out / f"traced{i}", venv))
        floor = floor_ms(scenario, args.rate)
    finally:
        tmp.cleanup()
    load = os.getloadavg()[0]
    print(f"composed hardware chain on emulated drives, {args.scenario}, {args.rate:g} Hz free-run, "
          f"{args.duration:g} s a run, load average {load:.1f} at the end")

    def chain(res):
        return res["cpu_by_process"].get("control_chain", {})

    for label, runs in (("as it is", plain), ("traced", traced)):
        for res in runs:
            by = "; ".join(f"{name} {kinds['total']:.3f} (" + ", ".join(
                f"{k} {v:.3f}" for k, v in kinds.items() if k != "total" and v >= 0.005) + ")"
                for name, kinds in sorted(res["cpu_by_process"].items(), key=lambda kv: -kv[1]["total"])
                if kinds["total"] >= 0.005)
            rec = res["recording"]
            skipped = (f"{rec['cycles_skipped']} cycles skipped" if rec["cycles_skipped"] is not None
                       else f"no analysis: {rec['refused']}")
            print(f"  {label:9s} CPU ms/step: {by}; {skipped}")
    cells: dict = defaultdict(float)
    for res in traced:
        for key, v in res["cells"].items():
            cells[key] += v / len(traced)
    nodes = sorted({n for n, _ in cells}, key=lambda n: -sum(v for (m, _), v in cells.items() if m == n))
    nodes = [n for n in nodes if sum(v for (m, _), v in cells.items() if m == n) >= 0.0005]
    stages = [s for s in STAGE_ORDER if any(cells.get((n, s), 0) >= 0.0005 for n in nodes)]
    print("\ncontrol_chain's Python CPU per step by node and stage (ms, traced runs' mean):")
    print("  " + f"{'node':22s}" + "".join(f"{s:>11s}" for s in stages) + f"{'total':>9s}")
    for n in nodes:
        row = [cells.get((n, s), 0.0) for s in stages]
        print("  " + f"{n[:22]:22s}" + "".join(f"{v:11.3f}" for v in row) + f"{sum(row):9.3f}")
    col = [sum(cells.get((n, s), 0.0) for n in nodes) for s in stages]
    attributed = sum(col)
    total = sum(chain(r)["total"] for r in traced) / len(traced)
    plain_total = sum(chain(r)["total"] for r in plain) / len(plain)
    print("  " + f"{'all':22s}" + "".join(f"{v:11.3f}" for v in col) + f"{attributed:9.3f}")
    over = sum(r["overhead_ms"] for r in traced) / len(traced)
    print(f"  control_chain as it is {plain_total:.3f} ms/step, traced {total:.3f}: the tracer's cost "
          f"{total - plain_total:+.3f} measured, {over:.3f} estimated and taken off the cells; "
          + (f"C and unwrapped code (executor, rclpy's C, Fast DDS threads) {plain_total - attributed:.3f} ms"
             if attributed <= plain_total else
             f"the cells still over-state by {attributed - plain_total:.3f} ms: read them as shares"))
    print(f"floor: the batch loop's step (same kernels with the plant, no ROS) {floor:.4f} ms CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
