"""Run metrics, one definition for the batch simulator, the ROS stack and recorded runs.

All force metrics use the force the controller acted on (the F/T driver's output, /wrench),
projected on the surface's inward normal: f_n = f_e . n with f_e = -f_tool, and the error
f_n - |f_d|.
- force.overshoot_N[i]: peak |f_n - f_d| in the window [t_s, t_s + T + window) after the i-th
  stiffness switch at t_s, with T its transition time (0: a step) and window
  overshoot_window_s, cut at the next switch.
- force.steady_state_error_N[i]: mean of f_n - f_d over the last `settle_window_s` before
  each switch and before the end of the run (one more entry than switches).
- force.rms_error_N: RMS of f_n - f_d after the initial contact transient (t >= skip_s).
- position.rms_error_m: RMS of the tangential tracking error (x - x_e(t)) . t_hat, the motion
  task along the surface (the normal position is set by the force loop).
- contact_lost_fraction: fraction of samples with f_n below the contact threshold, t >= skip_s.

A row whose f_n or f_d is not finite (a recorded step the chain left unanswered, or one missing
from /wrench: RunLog rows of a recording are NaN there) counts in no force metric, one whose x
or manipulability is not (no joint state) in no position or manipulability metric; a metric
with no finite row is NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MetricsContext:
    """What the metrics need to know of the scenario."""

    normal: np.ndarray
    path_start: np.ndarray
    path_velocity: np.ndarray
    switch_times: tuple
    contact_threshold: float
    transition_times: tuple = ()   # one per switch (s); missing ones: 0, a step
    skip_s: float = 0.5
    overshoot_window_s: float = 0.5
    settle_window_s: float = 0.2


def _of(reduce, values: np.ndarray) -> float:
    """reduce(values) as a float; NaN for no values (a metric with no finite row)."""
    return float(reduce(values)) if values.size else float("nan")


def _rms(values: np.ndarray) -> float:
    return np.sqrt(np.mean(values ** 2))


def compute_metrics(t, f_tool, f_d, x, manipulability, ctx: MetricsContext) -> dict:
    """Metrics of one run from its time series (arrays with one row per control step)."""
    t = np.asarray(t, dtype=float)
    n = np.asarray(ctx.normal, dtype=float)
    tangent = np.array([-n[1], n[0]])
    f_n = -np.asarray(f_tool)[:, :2] @ n
    f_d_n = np.asarray(f_d)[:, :2] @ n
    err = f_n - f_d_n
    known = np.isfinite(err)
    end = t[-1] if t.size else 0.0

    overshoot, steady = [], []
    bounds = list(ctx.switch_times) + [end + (t[1] - t[0] if t.size > 1 else 0.0)]
    for i, ts in enumerate(ctx.switch_times):
        if ts > end:
            break
        ramp = ctx.transition_times[i] if i < len(ctx.transition_times) else 0.0
        stop = min(ts + ramp + ctx.overshoot_window_s, bounds[i + 1])
        win = (t >= ts) & (t < stop) & known
        overshoot.append(_of(np.max, np.abs(err[win])))
    for ts in [s for s in ctx.switch_times if s <= end] + [bounds[-1]]:
        win = (t >= ts - ctx.settle_window_s) & (t < ts) & known
        steady.append(_of(np.mean, err[win]))

    late = t >= ctx.skip_s
    late_known = late & known
    ref = np.asarray(ctx.path_start) + np.outer(t, ctx.path_velocity)
    pos_err = (np.asarray(x) - ref) @ tangent
    placed = late & np.isfinite(pos_err)
    w = np.asarray(manipulability, dtype=float)
    w = w[np.isfinite(w)]
    return {
        "force": {
            "desired_N": _of(np.median, f_d_n[known]),
            "overshoot_N": overshoot,
            "steady_state_error_N": steady,
            "rms_error_N": _of(_rms, err[late_known]),
            "max_N": _of(np.max, f_n[known]),
        },
        "manipulability": {
            "mean": _of(np.mean, w),
            "min": _of(np.min, w),
            "unit": "m^2",
        },
        "position": {"rms_error_m": _of(_rms, pos_err[placed])},
        "contact_lost_fraction": _of(np.mean, f_n[late_known] < ctx.contact_threshold),
    }
