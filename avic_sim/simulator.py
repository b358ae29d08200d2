"""Batch simulator: run one scenario's closed loop in one process and collect its time series."""
from __future__ import annotations

import time

import numpy as np

from avic_control.force_loop import MODES
from avic_control.loop import ClosedLoop
from avic_control.scenario import Scenario, build_arm
from avic_control.stability import check_gamma
from avic_ros.progress import Progress, run_line
from avic_sim.metrics import MetricsContext, compute_metrics
from avic_sim.run_log import RunLog

MODE_DTYPE = f"<U{max(map(len, MODES))}"
PROGRESS_STEPS = 2500  # steps between two looks at the progress (a line at most every PROGRESS_S)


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
    at most its max_duration_s); its progress on stderr (progress.Progress: a bar on a terminal,
    else a line a second and the last one; progress False: none). The log's columns are allocated up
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
    # A bar or a line only once the run has lasted a second; in a log its last line always.
    last = steps - 1
    period_s = scenario.period_s
    with Progress(f"{scenario.name}/{controller}/{ik}", last * period_s, unit="s", enabled=progress is not False,
                  delay_s=1.0, line=lambda done, wall: run_line(done, last * period_s, wall),
                  postfix=lambda done, wall: f"{done / wall:.1f}x real time" if wall > 0 else "") as bar:
        for k in range(1, steps, PROGRESS_STEPS):   # ClosedLoop.fill: compiled, the same numbers as step()
            stop = min(k + PROGRESS_STEPS, steps)
            loop.fill(cols, k, stop)
            bar.set((stop - 1) * period_s)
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
