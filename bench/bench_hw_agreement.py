"""How closely the emulated hardware graph follows the batch run, lockstep and free-run side by side.

    .venv/bin/python bench/bench_hw_agreement.py [--scenario flat] [--duration 10] [--rates 250,1000]
        [--keep DIR]

For each rate: `scripts/run_hw.sh --emulate --composed` in lockstep, then in free-run (the
issue's "done when" run), each against `avic sim` of the same scenario and rate (250 Hz with
`sensor.cutoff_hz=100.0`, below its Nyquist frequency). The deviations are test_hw_graph's, over
the whole run rather than its 1 s; a free-run run is read on the batch's time grid (np.interp of
its wall-clock stamps). test_hw_graph compares the forces once the contact transient has decayed
(0.6 s); over the 10 s each stiffness step starts a transient of its own, so `max |df|` leaves
out 0.6 s after each as well, and `at k_e steps` gives the largest difference in those windows:
  skipped     cycles of the period grid with no step (avic analyze)
  max |df|    largest |f_hw - f_batch| once the transients decayed (N)   test_hw_graph: < 0.3 over 1 s
  at k_e steps  the same, 0.6 s after each stiffness step (N)
  df steady   mean force difference from 0.9 s on (N)             < 0.1
  max |dq|    largest joint-angle difference (rad)                < 2e-3
  w mean      manipulability mean, relative to the batch's        within 1e-3
  dF max      peak force difference (N)                           < 2
Prints the table; exit 0 whatever the numbers are (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avic_control.scenario import load_scenario, rate_override  # noqa: E402
from avic_sim.recording.series import run_log_from_mcap  # noqa: E402
from avic_sim.simulator import run, run_metrics  # noqa: E402


SETTLE_S = 0.6
"""test_hw_graph's: the force transient after contact has decayed this long after it started."""


def deviations(hw, batch, steps_s=()) -> dict:
    """test_hw_graph's comparisons of a recorded run with the batch run, on the batch's grid;
    steps_s: the stiffness steps' instants (s), each the start of a transient."""
    f_hw = np.interp(batch.t, hw.t, np.linalg.norm(hw.wrench[:, :2], axis=1))
    f_b = np.linalg.norm(batch.wrench[:, :2], axis=1)
    q_hw = np.column_stack([np.interp(batch.t, hw.t, hw.q[:, j]) for j in range(hw.q.shape[1])])
    m_hw, m_b = run_metrics(hw), run_metrics(batch)
    transient = batch.t < SETTLE_S
    for t_s in steps_s:
        transient |= (batch.t >= t_s) & (batch.t < t_s + SETTLE_S)
    df = np.abs(f_hw - f_b)
    stepped = transient & (batch.t >= SETTLE_S)
    return {"max_df": float(np.max(df[~transient])),
            "df_steps": float(np.max(df[stepped])) if stepped.any() else float("nan"),
            "df_steady": float(np.mean(f_hw[batch.t >= 0.9]) - np.mean(f_b[batch.t >= 0.9])),
            "max_dq": float(np.max(np.abs(q_hw - batch.q))),
            "w_mean": m_hw["manipulability"]["mean"] / m_b["manipulability"]["mean"] - 1.0,
            "dF_max": m_hw["force"]["max_N"] - m_b["force"]["max_N"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rates", default="250,1000")
    ap.add_argument("--keep", metavar="DIR", help="keep the runs in DIR")
    args = ap.parse_args()
    try:
        rates = [float(r) for r in args.rates.split(",")]
    except ValueError:
        ap.error("--rates: comma-separated numbers")
    base = Path(args.keep or tempfile.mkdtemp(prefix="bench_hw_agreement."))
    print(f"{args.scenario}, {args.duration:g} s; deviations from `avic sim` of the same scenario and rate")
    print(f"  {'rate':>6}  {'timing':9} {'skipped':>8} {'max |df|':>9} {'at k_e steps':>12} {'df steady':>10} "
          f"{'max |dq|':>9} {'w mean':>9} {'dF max':>7}")
    for rate in rates:
        sets = {"sensor.cutoff_hz": 100.0} if rate <= 250 else {}
        scenario = load_scenario(args.scenario, {**sets, **rate_override(rate)})
        batch = run(scenario, "avic", "dls", duration=args.duration, progress=False)
        for timing in ("lockstep", "free-run"):
            out = base / f"{timing}-{rate:g}"
            cmd = ["bash", str(ROOT / "scripts" / "run_hw.sh"), args.scenario, "--emulate", "--composed",
                   "--timing", timing, "--rate", f"{rate:g}", "--duration", f"{args.duration:g}", "--json",
                   "--out", str(out)]
            for key, value in sets.items():
                cmd += ["--set", f"{key}={value}"]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            if done.returncode != 0:
                print(f"  {rate:6g}  {timing:9} failed (exit {done.returncode}): {done.stderr.strip()[-300:]}")
                continue
            skipped = json.loads(done.stdout)["recording"].get("cycles_skipped", 0)
            d = deviations(run_log_from_mcap(out / "run.mcap"), batch,
                           [t for t in scenario.stiffness_times if 0 < t < args.duration])
            print(f"  {rate:6g}  {timing:9} {skipped:8d} {d['max_df']:9.3f} {d['df_steps']:12.3f} "
                  f"{d['df_steady']:+10.4f} {d['max_dq']:9.2e} {d['w_mean']:+9.2e} {d['dF_max']:+7.2f}", flush=True)
    print(f"runs in {base}" if args.keep else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
