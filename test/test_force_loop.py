"""The controller's input checks: hold on NaN or stale data, retract on over-force, resume bumplessly."""
import numpy as np
import pytest

from avic_control.force_loop import ForceLoop
from avic_control.impedance import AdaptiveImpedance
from avic_control.trajectory import SurfaceTask

TASK = SurfaceTask.create([0.165, 0.17], [0.0, -0.05], [1.0, 0.0], 20.0)


def loop():
    ctrl = AdaptiveImpedance(TASK, [1, 1], [260, 260], [40, 40], [0.05, 0.05], 0.002, period_ns=1_000_000)
    return ForceLoop(ctrl, max_age_s=0.05, force_limit_N=100.0, retract_m=0.005)


def wrench(fx):
    return np.array([-fx, 0.0, 0.0, 0.0, 0.0, 0.0])  # force ON the tool pushes back (-x)


def test_nan_wrench_holds_and_resumes_without_a_jump():
    fl = loop()
    for k in range(100):
        good = fl.step(k * 1e-3, wrench(15.0))
    held = fl.step(0.1, np.array([np.nan] * 6))
    assert held.mode == "hold" and "non-finite" in held.reason
    assert held.x_c == pytest.approx(good.x_c, abs=0)
    state = fl.controller.state.copy()
    fl.step(0.101, np.array([np.inf] * 6))
    assert np.array_equal(fl.controller.state, state)  # the loop did not act
    resumed = fl.step(0.2, wrench(15.0))
    assert resumed.mode == "contact"
    # One step of motion from the held command, not a jump to where the path went meanwhile.
    assert np.linalg.norm(resumed.x_c - held.x_c) < 1e-3  # the path moved 5 mm during the hold


def test_stale_wrench_holds():
    fl = loop()
    fl.step(0.0, wrench(15.0))
    out = fl.step(0.001, wrench(15.0), now=0.2)
    assert out.mode == "hold" and "old" in out.reason


def test_force_limit_retracts_then_resumes_below_half_the_limit():
    fl = loop()
    before = fl.step(0.0, wrench(20.0)).x_c
    out = fl.step(0.001, wrench(150.0))
    assert out.mode == "retract"
    assert out.x_c == pytest.approx(before - [0.005, 0.0])
    assert fl.step(0.002, wrench(60.0)).mode == "retract"   # hysteresis: still above 50 N
    assert fl.step(0.003, wrench(20.0)).mode == "contact"


def test_desired_force_change_is_validated():
    fl = loop()
    fl.set_desired([15.0, 0.0])
    assert fl.step(0.0, wrench(15.0)).f_d == pytest.approx([15.0, 0.0])
    with pytest.raises(ValueError):
        fl.set_desired([np.nan, 0.0])
