"""What `avic sim --out DIR` writes: metrics.json and the figures of a run."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from avic_sim import strict_json
from avic_sim.figures import write_figures
from avic_sim.recording.batch import write_run_mcap
from avic_sim.run_log import RunLog
from avic_sim.simulator import metrics_context


def figure_series(log: RunLog) -> dict:
    """The arrays write_figures() plots, from a batch run."""
    ctx = metrics_context(log.scenario)
    n = ctx.normal
    env = None
    return {
        "t": log.t,
        "x": log.x,
        "x_ref": ctx.path_start + np.outer(log.t, ctx.path_velocity),
        "f_n": -log.wrench[:, :2] @ n,
        "f_d_n": log.f_d @ n,
        "manipulability": log.manipulability,
        "psi": log.psi if log.controller == "avic" else None,
        "surface": env,
    }


def write_run(log: RunLog, metrics: dict, out_dir: Path, mcap: bool = True) -> list:
    """metrics.json, the figures and (mcap) run.mcap: the run's topics as the ROS graph carries
    them (avic_sim.recording.batch.write_run_mcap), which `avic analyze` reads back."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(strict_json.dumps(metrics) + "\n")
    sc = log.scenario
    title = f"{sc.name}: {log.controller} + {log.ik}"
    written = [out_dir / "metrics.json"] + write_figures(figure_series(log), out_dir, title,
                                                         metrics_context(sc).switch_times)
    if mcap:
        write_run_mcap(log, out_dir / "run.mcap")
        written.append(out_dir / "run.mcap")
    return written
