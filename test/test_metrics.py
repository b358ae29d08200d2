"""compute_metrics on the rows a recording has: unanswered or missing steps are NaN rows."""
from __future__ import annotations

import numpy as np
import pytest

from avic_control.scenario import load_scenario
from avic_sim.metrics import compute_metrics
from avic_sim.simulator import metrics_context, run


@pytest.fixture(scope="module")
def flat():
    """AVIC + DLS on flat for 1.5 s: past skip_s and the first settle window."""
    sc = load_scenario("flat")
    log = run(sc, "avic", "dls", duration=1.5, progress=False)
    return log, metrics_context(sc)


def _metrics(log, ctx, rows=slice(None), **nan_rows):
    columns = {name: np.array(getattr(log, name), dtype=float)[rows] for name in ("t", "wrench", "f_d", "x",
                                                                                   "manipulability")}
    for name, index in nan_rows.items():
        columns[name][index] = np.nan
    return compute_metrics(columns["t"], columns["wrench"], columns["f_d"], columns["x"], columns["manipulability"],
                           ctx)


def test_steps_without_the_chains_answer_or_a_joint_state_count_in_no_metric(flat):
    """Seen: `avic analyze` of a run whose last step went unanswered (Ctrl-C) said "rms force
    error nan N". The metrics of a log with NaN rows are those of the log without them."""
    log, ctx = flat
    n = len(log.t)
    gap = np.r_[700:720]                                  # an F/T dropout mid-run: no answer
    kept = np.setdiff1d(np.arange(n - 1), gap)           # ... and the last step unanswered too
    holes = _metrics(log, ctx, f_d=np.r_[gap, n - 1], x=[900], manipulability=[900])
    force, full = holes["force"], _metrics(log, ctx)["force"]
    assert np.isfinite(force["rms_error_N"]) and np.isfinite(holes["position"]["rms_error_m"])
    without = _metrics(log, ctx, rows=kept)["force"]
    for key in ("rms_error_N", "max_N", "desired_N"):
        assert force[key] == pytest.approx(without[key], rel=1e-12), key
    assert force["rms_error_N"] != pytest.approx(full["rms_error_N"], rel=1e-6)  # the gap's rows did count before
    placed = np.setdiff1d(np.arange(n), [900])
    assert holes["position"]["rms_error_m"] == pytest.approx(_metrics(log, ctx, rows=placed)["position"]["rms_error_m"],
                                                             rel=1e-12)
    assert holes["manipulability"]["mean"] == pytest.approx(np.mean(np.asarray(log.manipulability)[placed]), rel=1e-12)


def test_a_run_with_no_answered_step_has_nan_force_metrics(flat):
    log, ctx = flat
    metrics = _metrics(log, ctx, f_d=slice(None))
    assert np.isnan(metrics["force"]["rms_error_N"]) and np.isnan(metrics["force"]["max_N"])
    assert all(np.isnan(v) for v in metrics["force"]["steady_state_error_N"])
    assert np.isfinite(metrics["manipulability"]["mean"])
