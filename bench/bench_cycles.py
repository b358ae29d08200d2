"""Why a free-run cycle of the composed hardware chain comes late: each cycle's time line over a
run, each late tick put down to one cause, beside a trivial loop's wake-ups under the same load.

    .venv/bin/python bench/bench_cycles.py [--duration 10] [--rate 1000] [--scenario flat]
        [--load 0] [--repeat 1] [--keep DIR]

Runs `scripts/run_hw.sh SCENARIO --emulate --composed --timing free-run` (bench_rates.run_hw)
with control_chain under bench/cycle_trace.py over the stepping window (drives enabled -> the
bridge's `done`), `--repeat` times, each time followed by bench_rates' floor loop (SCHED_FIFO
CYCLE_FIFO_PRIORITY, the CPU latency request held, as servo_bridge's cycle) on the same
deadlines for as long, busy for the chain's p50 work a cycle; `--load N` busy Python loops
beside both. Per run:
  tick, feedback, flush, pump  p50 / p99 / max (ms) of each span (cycle_trace.py), and busy: a
                               tick plus the chain's deliveries (pumps) before the next tick;
  late ticks                   the ticks more than 1.5 periods after the one before (servo_bridge's
                               overruns; each skips a period of the grid or more), by cause:
    woke late    the tick and the work after it ended in time, and the thread was idle more
                 than half a period past the next deadline: the OS woke it late;
    drives late  else, the wait for the drives' answer took more than 0.3 of a period;
    work         else: the tick and the chain's work took more than a period;
  gc                           the collections in the window, by generation;
  floor                        the floor loop's misses (its work done more than a period after
                               its deadline) per 10,000 periods, and its wake-up p99.
Prints the table; exit 0 whatever the numbers (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_rates import CYCLE_CPU_LATENCY_US, CYCLE_FIFO_PRIORITY, run_floor, run_hw  # noqa: E402
from bench_step_cost import traced_venv  # noqa: E402

WOKE_LATE = 0.5     # of a period: idle past the deadline
DRIVES_LATE = 0.3   # of a period: the wait for the drives' answer
CAUSES = ("woke late", "drives late", "work")


def _per_tick(tick_starts: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """The time of the spans that started in each tick's period (from its start to the next's)."""
    total = np.zeros(len(tick_starts))
    index = np.searchsorted(tick_starts, spans[:, 0], side="right") - 1
    inside = index >= 0
    np.add.at(total, index[inside], (spans[:, 1] - spans[:, 0])[inside])
    return total


def _stats(durations: np.ndarray) -> tuple[float, float, float]:
    """p50, p99 and max of durations (s), in ms."""
    d = durations * 1e3 if len(durations) else np.zeros(1)
    return float(np.percentile(d, 50)), float(np.percentile(d, 99)), float(d.max())


def late_ticks(spans: dict, period_s: float) -> dict:
    """The cycle's spans (cycle_trace.py's) summed up, and its late ticks by cause (module doc)."""
    span = {kind: np.array(v).reshape(-1, 2) for kind, v in spans.items()}
    tick = span["tick"]
    gaps = np.diff(tick[:, 0])
    waited = _per_tick(tick[:, 0], span["feedback"])
    busy = (tick[:, 1] - tick[:, 0]) + _per_tick(tick[:, 0], span["pump"])   # + the chain's deliveries
    causes = dict.fromkeys(CAUSES, 0)
    for i in np.flatnonzero(gaps > 1.5 * period_s):
        idle_past = gaps[i] - busy[i] - period_s
        if idle_past > WOKE_LATE * period_s and busy[i] < period_s:
            causes["woke late"] += 1
        elif waited[i] > DRIVES_LATE * period_s:
            causes["drives late"] += 1
        else:
            causes["work"] += 1
    return {"ticks": len(tick), "late": int((gaps > 1.5 * period_s).sum()), "causes": causes,
            "spans": {kind: _stats(v[:, 1] - v[:, 0]) for kind, v in span.items()},
            "busy": _stats(busy)}


def traced_run(args, out: Path, venv: Path) -> dict:
    trace = out / "cycles.json"
    env = dict(os.environ, AVIC_VENV=str(venv), AVIC_CYCLE_OUT=str(trace))

    def mark(pids):
        os.kill(pids["control_chain"], signal.SIGUSR2)

    res = run_hw(args.scenario, args.duration, args.rate, out, on_running=mark, on_done=mark, env=env)
    data = json.loads(trace.read_text())
    res["cycles"] = late_ticks(data["spans"], 1.0 / args.rate)
    res["cycles"]["gc"] = np.bincount([g for _, g in data["gc"]], minlength=3).tolist()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of free-run per run (default 10)")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--load", type=int, default=0, help="busy Python loops beside the runs")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--keep", metavar="DIR", help="keep logs, recordings and the time lines in DIR")
    args = ap.parse_args(argv)
    if args.duration <= 1 or args.rate <= 0 or args.repeat < 1 or args.load < 0:
        ap.error("--duration > 1, --rate > 0, --repeat >= 1, --load >= 0")
    tmp = tempfile.TemporaryDirectory()
    out = Path(args.keep or tmp.name)
    venv = traced_venv(Path(os.environ.get("AVIC_VENV", ROOT / ".venv")), Path(tmp.name) / "venv",
                       ROOT / "bench" / "cycle_trace.py")
    load = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.load)]
    rows = []
    try:
        for i in range(args.repeat):
            (out / f"run{i}").mkdir(parents=True, exist_ok=True)
            res = traced_run(args, out / f"run{i}", venv)
            floor = run_floor(args.rate, res["cycles"]["busy"][0] * 1e-3, args.duration, CYCLE_FIFO_PRIORITY,
                              CYCLE_CPU_LATENCY_US)
            rows.append((res, floor))
    finally:
        for busy in load:
            busy.kill()
            busy.wait()
        tmp.cleanup()
    print(f"composed hardware chain on emulated drives, {args.scenario}, {args.rate:g} Hz free-run, "
          f"{args.duration:g} s a run, {args.load} busy loops beside, load average {os.getloadavg()[0]:.1f} at the end")
    print("  spans p50 / p99 / max (ms): " + ", ".join(("tick", "feedback", "flush", "pump", "busy")))
    for res, floor in rows:
        c = res["cycles"]
        spans = {**c["spans"], "busy": c["busy"]}
        print("  " + "; ".join(f"{k} {p50:.3f} / {p99:.3f} / {mx:.2f}" for k, (p50, p99, mx) in spans.items()))
        per = 1e4 / max(c["ticks"], 1)
        print(f"    late ticks {c['late']} of {c['ticks']} ({c['late'] * per:.1f} per 10k): "
              + ", ".join(f"{k} {n}" for k, n in c["causes"].items())
              + f"; gc by generation {c['gc']}; control_chain CPU {res['cpu_by_process']['control_chain']['total']:.3f}"
              f" ms/step; floor ({floor['sched']}, busy {floor['work_ms']:.3f} ms): misses {floor['misses']} of "
              f"{floor['steps']} ({floor['misses'] * 1e4 / max(floor['steps'], 1):.1f} per 10k), wake-up p99 "
              f"{floor['late_p99_ms']:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
