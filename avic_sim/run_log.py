"""RunLog: the time series of one run, whether simulated (simulator.run) or recorded
(recording.series.run_log_from_mcap), the input of metrics and figures."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from avic_control.scenario import Scenario


@dataclass
class RunLog:
    """Time series of a run, one row per control step (SI units, base_link frame)."""

    scenario: Scenario
    controller: str
    ik: str
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    q_cmd: np.ndarray
    x: np.ndarray
    x_c: np.ndarray
    wrench: np.ndarray
    f_tool_true: np.ndarray
    f_d: np.ndarray
    psi: np.ndarray
    mode: np.ndarray
    raw_wrench: np.ndarray
    manipulability: np.ndarray
    k_e: np.ndarray
    wall_time_s: float = 0.0
    free_run: bool = False
    """The run's owner stepped on the wall clock (a free-run recording, steps.free_running), not
    as fast as the loop computed or the chain answered: wall_time_s gives no real-time factor."""
    extra: dict = field(default_factory=dict)
