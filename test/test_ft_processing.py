"""F/T processing: frame rotation round trip, Butterworth response, tare, saturation, dropout."""
import math
import time

import numpy as np
import pytest
from scipy.signal import sosfreqz

from avic_control.ft_processing import WrenchProcessor
from avic_control.plant.sensor import FtSensorModel

FS = 1000.0  # 1 ms control period
DT = 1.0 / FS


def processor(cutoff=200.0, order=2, **kw):
    return WrenchProcessor(cutoff, FS, order, rated_force_N=kw.pop("rated_force_N", 660.0), **kw)


def wrench(fx=0.0, fy=0.0):
    return np.array([fx, fy, 0.0, 0.0, 0.0, 0.0])


def test_rotation_round_trip_with_a_moving_tool():
    sensor = FtSensorModel(0.0, np.zeros(6), seed=1, rated_force_N=660.0)
    proc = processor()
    f_tool = np.array([-20.0, 3.0])
    for k in range(300):
        phi = 1.7 + 0.5 * math.sin(2 * math.pi * 0.5 * k * DT)  # the tool turns, f_tool does not
        out = proc.process(k * DT, sensor.measure(f_tool, phi), phi)
        np.testing.assert_allclose(out[:2], f_tool, atol=1e-9)
        np.testing.assert_allclose(out[2:], 0.0, atol=1e-12)


def test_torque_is_rotated_with_the_force():
    out = processor().process(0.0, np.array([1.0, 0.0, 0.0, 0.5, 0.0, 0.2]), math.pi / 2)
    np.testing.assert_allclose(out, [0.0, 1.0, 0.0, 0.0, 0.5, 0.2], atol=1e-12)


def test_constant_input_has_no_transient_and_a_step_settles_to_dc_gain_one():
    proc = processor()
    outs = np.array([proc.process(k * DT, wrench(5.0, -20.0), 0.0) for k in range(50)])
    np.testing.assert_allclose(outs[:, :2], np.tile([5.0, -20.0], (50, 1)), atol=1e-12)
    outs = np.array([proc.process((50 + k) * DT, wrench(15.0, -20.0), 0.0) for k in range(200)])
    assert outs[0, 0] < 15.0  # the step is filtered ...
    assert outs[-1, 0] == pytest.approx(15.0, abs=1e-9)  # ... and passes at DC gain 1


def amplitude_at(freq_hz, proc, periods_skip=40, periods_fit=40):
    """Steady-state amplitude of Fx for a unit sine on Fx, by a least-squares fit at freq_hz."""
    n_skip = int(round(periods_skip * FS / freq_hz))
    n_fit = int(round(periods_fit * FS / freq_hz))
    t = np.arange(n_skip + n_fit) * DT
    u = np.sin(2 * math.pi * freq_hz * t)
    y = np.array([proc.process(tk, wrench(uk), 0.0)[0] for tk, uk in zip(t, u)])
    w = 2 * math.pi * freq_hz * t[n_skip:]
    basis = np.column_stack([np.sin(w), np.cos(w)])
    (a, b), *_ = np.linalg.lstsq(basis, y[n_skip:], rcond=None)
    return math.hypot(a, b)


@pytest.mark.parametrize("cutoff, order", [(200.0, 2), (50.0, 2), (100.0, 3), (30.0, 4)])
def test_minus_3db_at_the_cutoff(cutoff, order):
    proc = processor(cutoff, order)
    measured = amplitude_at(cutoff, proc)
    _, h = sosfreqz(proc.sos, worN=[cutoff], fs=FS)
    assert measured == pytest.approx(abs(h[0]), rel=1e-3)
    assert measured == pytest.approx(1 / math.sqrt(2), rel=1e-3)  # Butterworth: -3.01 dB at f_c
    # Well inside the pass band the gain matches scipy's response as well.
    proc = processor(cutoff, order)
    _, h = sosfreqz(proc.sos, worN=[cutoff / 5], fs=FS)
    assert amplitude_at(cutoff / 5, proc) == pytest.approx(abs(h[0]), rel=1e-3)


def test_tare_removes_the_bias():
    bias = np.array([1.5, -2.0, 0.7, 0.01, -0.02, 0.03])
    sensor = FtSensorModel(0.02, bias, seed=3, rated_force_N=660.0)
    proc = processor()
    unloaded = np.array([sensor.measure([0.0, 0.0], 1.7) for _ in range(400)])
    estimate = proc.tare(unloaded)
    np.testing.assert_allclose(estimate, bias, atol=4 * 0.02 / math.sqrt(400))
    np.testing.assert_allclose(proc.bias, estimate)
    f_tool = np.array([-20.0, 0.0])
    outs = np.array([proc.process(k * DT, sensor.measure(f_tool, 1.7), 1.7) for k in range(1000)])
    np.testing.assert_allclose(outs[100:, :2].mean(axis=0), f_tool, atol=0.01)
    np.testing.assert_allclose(outs[100:, 3:].mean(axis=0), 0.0, atol=1e-12)
    proc.reset_tare()
    np.testing.assert_array_equal(proc.bias, np.zeros(6))


def test_tare_needs_n_by_6_finite_samples():
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        processor().tare(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="finite"):
        processor().tare(np.full((2, 6), np.nan))


def test_saturation_flag_at_98_percent_of_the_rated_force():
    proc = processor(rated_force_N=100.0)
    proc.process(0.0, wrench(97.9), 0.0)
    assert not proc.status.saturated
    proc.process(DT, wrench(0.0, -98.0), 0.0)
    assert proc.status.saturated
    proc.process(2 * DT, wrench(10.0), 0.0)
    assert not proc.status.saturated


def test_dropout_on_a_time_gap_restarts_the_filter():
    proc = processor(dropout_timeout_s=0.005)
    for k in range(10):
        proc.process(k * DT, wrench(10.0), 0.0)
        assert not proc.status.dropout
    out = proc.process(9 * DT + 0.0051, wrench(30.0), 0.0)
    assert proc.status.dropout
    np.testing.assert_allclose(out[0], 30.0)  # stale filter state dropped: no step transient
    proc.process(9 * DT + 0.0061, wrench(30.0), 0.0)
    assert not proc.status.dropout


def test_default_dropout_timeout_is_five_sample_periods():
    assert processor().dropout_timeout_s == pytest.approx(0.005)


@pytest.mark.parametrize("bad", [wrench(np.nan), wrench(0.0, np.inf)])
def test_dropout_on_non_finite_input_holds_the_output(bad):
    proc = processor()
    last = proc.process(0.0, wrench(12.0, -3.0), 0.0)
    state = proc.state.copy()
    out = proc.process(DT, bad, 0.0)
    assert proc.status.dropout
    np.testing.assert_array_equal(out, last)
    np.testing.assert_array_equal(proc.state, state)
    proc.process(2 * DT, wrench(12.0, -3.0), 0.0)
    assert not proc.status.dropout
    assert proc.status.samples == 3


def test_state_is_one_vector_that_snapshots_the_filter():
    proc = processor(100.0, 3)
    assert proc.state.shape == (2 * 2 * 6,)  # order 3: two second-order sections, six channels
    rng = np.random.default_rng(0)
    for k in range(20):
        proc.process(k * DT, rng.normal(size=6), 0.0)
    snapshot = proc.state.copy()
    x = rng.normal(size=6)
    first = proc.process(20 * DT, x, 0.0)
    proc.state = snapshot.copy()
    np.testing.assert_array_equal(proc.process(20 * DT, x, 0.0), first)


def test_cutoff_must_be_below_nyquist():
    with pytest.raises(ValueError, match="Nyquist"):
        processor(cutoff=500.0)


def test_per_sample_cost_is_small():
    proc = processor()
    x = wrench(1.0, 2.0)
    start = time.perf_counter()
    for k in range(5000):
        proc.process(k * DT, x, 0.3)
    assert (time.perf_counter() - start) / 5000 < 100e-6  # well under the 1 ms period
