"""Batch simulator: run one scenario's closed loop in one process and collect its time series."""
from __future__ import annotations

import sys
import time

import numpy as np
from tqdm import tqdm

from avic_control.force_loop import MODES
from avic_control.loop import ClosedLoop
from avic_control.scenario import Scenario, build_arm
from avic_control.stability import check_gamma
from avic_sim.metrics import MetricsContext, compute_metrics
from avic_sim.run_log import RunLog

MODE_DTYPE = f"<U{max(map(len, MODES))}"
PROGRESS_STEPS = 2500  # steps between two updates of the progress bar


def metrics_context(scenario: Scenario) -> MetricsContext:
    tr = scenario.trajectory
    n = np.asarray(scenario.surface["normal"], dtype=float)
    return MetricsContext(
        normal=n / np.linalg.norm(n),
        path_start=np.asarray(tr["start_m"], dtype=float),
        path_velocity=np.asarray(tr["velocity_m_s"], dtype=float),
        switch_times=tuple(float(s) for s in scenario.stiffness_times[1:]),
        transition_times=scenario.stiffness.transitions_s,
        contact_threshold=scenario.force["contact_threshold_N"],
    )


def run(scenario: Scenario, controller: str = "avic", ik: str = "dls", duration: float | None = None,
        progress: bool | None = None, loop: ClosedLoop | None = None, check_stability: bool = True) -> RunLog:
    """Run the closed loop for `duration` s (Scenario.run_duration: None or 0 the scenario's,
    at most its max_duration_s); progress bar on stderr. The log's columns are allocated up
    front, a fixed number of bytes a step (324 for a 3R arm). An AVIC gamma that
    stability.check_gamma finds unstable is refused unless check_stability is False (a sweep
    runs it to map the outcome)."""
    steps = scenario.steps(duration)
    loop = ClosedLoop(scenario, controller, ik) if loop is None else loop
    if check_stability and loop.controller_kind == "avic":
        check_gamma(scenario, loop.controller.gamma)
    arm = build_arm(scenario)
    env = loop.plant.environment
    start = time.perf_counter()
    sample = loop.step()
    cols = {name: np.empty((steps, *np.shape(value)), dtype=MODE_DTYPE if name == "mode" else float)
            for name, value in vars(sample).items()}
    for name, col in cols.items():
        col[0] = getattr(sample, name)
    # The bar appears only if the run lasts longer than a second (mininterval/delay).
    bar = tqdm(total=steps, unit="step", file=sys.stderr, delay=1.0, mininterval=0.5, leave=False,
               disable=(progress is False) or (progress is None and not sys.stderr.isatty()),
               desc=f"{scenario.name}/{controller}/{ik}")
    with bar:
        bar.update(1)
        for k in range(1, steps, PROGRESS_STEPS):   # ClosedLoop.fill: compiled, the same numbers as step()
            stop = min(k + PROGRESS_STEPS, steps)
            loop.fill(cols, k, stop)
            bar.update(stop - k)
    wall = time.perf_counter() - start
    x, w = arm.tool_kinematics(cols["q"])
    return RunLog(scenario=scenario, controller=controller, ik=ik, x=x, manipulability=w,
                  k_e=env.schedule.over(cols["t"]), wall_time_s=wall, **cols)


def run_metrics(log: RunLog) -> dict:
    """metrics.json content: identification of the run plus compute_metrics(), and
    real_time_factor: the run's time per second of wall time, None without a wall time or for a
    free run (RunLog.free_run: it went at the wall clock's pace)."""
    sc = log.scenario
    out = {
        "scenario": sc.name,
        "controller": log.controller,
        "ik": log.ik,
        "duration_s": float(log.t[-1] - log.t[0]),
        "control_period_s": sc.period_s,
    }
    out.update(compute_metrics(log.t, log.wrench, log.f_d, log.x, log.manipulability, metrics_context(sc)))
    paced = log.wall_time_s and not log.free_run
    out["real_time_factor"] = float((log.t[-1] - log.t[0]) / log.wall_time_s) if paced else None
    return out
