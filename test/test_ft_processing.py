"""F/T processing: frame rotation round trip, Butterworth response, tare, saturation, dropout.

scipy is a test dependency here (the reference design); the module under test must not need it.
"""
import math
import subprocess
import sys
import time
from fractions import Fraction

import numpy as np
import pytest

from avic_control.ft_processing import WrenchProcessor, butter_lowpass_sos, filter_step, sos_steady_state
from avic_control.plant.sensor import FtSensorModel
from avic_control.tool_load import ToolLoad

FS = 1000.0  # 1 ms control period
DT = 1.0 / FS


def processor(cutoff=200.0, order=2, **kw):
    return WrenchProcessor(cutoff, DT, order, rated_force_N=kw.pop("rated_force_N", 660.0), **kw)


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
    from scipy.signal import sosfreqz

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
    estimate = proc.tare(unloaded, np.full(400, 1.7))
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
        processor().tare(np.zeros((10, 3)), np.zeros(10))
    with pytest.raises(ValueError, match="finite"):
        processor().tare(np.full((2, 6), np.nan), np.zeros(2))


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
    held = last.copy()
    last[:] = 99.0  # the caller's array: the held output is not it
    state = proc.state.copy()
    out = proc.process(DT, bad, 0.0)
    assert proc.status.dropout
    np.testing.assert_array_equal(out, held)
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


@pytest.mark.parametrize("order", [0, -1, 2.5, True, "2"])
def test_order_must_be_a_positive_integer(order):
    with pytest.raises(ValueError, match="order"):
        processor(order=order)


def chain_reference(raw, bias, weight, phi, sos, state, restart):
    """filter_step in numpy and scipy: (y, new state). Rotation as a matrix product, the filter
    by scipy's sosfilt from the given state or, on a restart, from sosfilt_zi times the input."""
    from scipy.signal import sosfilt, sosfilt_zi

    c, s = math.cos(phi), math.sin(phi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    w = np.asarray(raw) - bias - np.asarray(weight)
    x = np.concatenate([R @ w[:3], R @ w[3:]])
    zi = sosfilt_zi(sos)[:, :, None] * x if restart else np.reshape(state, (-1, 2, 6))
    y, zf = sosfilt(sos, x[None, :], axis=0, zi=zi)
    return y[0], zf.ravel()


def assert_close_to(actual, reference, rel=1e-12):
    """max |actual - reference| <= rel max |reference| (the error of a vector, not per entry)."""
    error = np.max(np.abs(actual - reference))
    assert error <= rel * np.max(np.abs(reference)), (error, actual, reference)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_filter_step_matches_its_reference_on_random_states(order):
    """The kernel on 200 random samples, biases, tool weights, tool angles, designs (scipy's
    butter, cutoff 0.01-0.45 fs) and filter states, half of them restarts, against
    chain_reference."""
    from scipy.signal import butter

    rng = np.random.default_rng(order)
    restarts = 0
    for _ in range(200):
        sos = butter(order, rng.uniform(0.01, 0.45) * FS, fs=FS, output="sos")
        n = sos.shape[0]
        raw = rng.normal(size=6) * [40.0, 40.0, 40.0, 4.0, 4.0, 4.0]
        bias = rng.normal(size=6) * [2.0, 2.0, 2.0, 0.1, 0.1, 0.1]
        weight = tuple((rng.normal(size=6) * [8.0, 8.0, 1.0, 0.1, 0.1, 0.5]).tolist())
        phi = rng.uniform(-2 * math.pi, 2 * math.pi)
        state = rng.normal(size=12 * n) * 30.0
        restart = bool(rng.integers(2))
        restarts += restart
        z, y = state.copy(), np.empty(6)
        filter_step(raw, bias, weight, phi, sos, sos_steady_state(sos), restart, z, y)
        y_ref, z_ref = chain_reference(raw, bias, weight, phi, sos, state, restart)
        assert_close_to(y, y_ref)
        assert_close_to(z, z_ref)
    assert 50 < restarts < 150


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_process_matches_the_reference_with_a_tool_a_bias_and_set_states(order):
    """process() with gravity compensation, a tare and the state overwritten at random (as a
    simulator does for a linearisation), sample by sample against chain_reference with the
    tool's weight at each angle; the first sample restarts the filter."""
    tool = ToolLoad(0.8, (0.01, 0.06), (0.0, -9.81))
    proc = processor(130.0, order, tool=tool)
    rng = np.random.default_rng(10 + order)
    proc.tare(rng.normal(size=(5, 6)), rng.uniform(-3.0, 3.0, 5))
    assert np.all(proc.bias != 0.0)
    for k in range(200):
        if k % 20 == 10:
            proc.state = rng.normal(size=proc.state.size) * 10.0
        state = proc.state.copy()
        raw, phi = rng.normal(size=6) * 30.0, rng.uniform(-math.pi, math.pi)
        out = proc.process(k * DT, raw, phi)
        y_ref, z_ref = chain_reference(raw, proc.bias, tool.wrench(phi), phi, proc.sos, state, k == 0)
        assert_close_to(out, y_ref)
        assert_close_to(proc.state, z_ref)


# (cutoff_hz, sample_rate_hz): the scenarios' 200 Hz at 1 kHz, low and high fractions of Nyquist,
# fc = fs / 4 (K = tan(pi fc / fs) = 1: a1 = 0), other rates. At fc/fs below ~0.01 scipy's own
# sosfilt_zi loses digits (1 + a1 + a2 ~ 4 K^2 cancels in its linear solve: 3e-12 at fc/fs = 0.001),
# see test_steady_state_is_exact_for_the_given_sections.
DESIGNS = [(200.0, 1000.0), (50.0, 1000.0), (10.0, 1000.0), (250.0, 1000.0), (499.0, 1000.0),
           (30.0, 500.0), (0.3, 10.0), (3000.0, 8000.0), (1000.0, 44100.0)]
ORDERS = range(1, 9)


def relative_to_rows(actual, reference):
    """Largest |actual - reference| of each row over the row's largest |reference| (a zero
    coefficient, e.g. a2 of the real pole's section or a1 at fc = fs / 4, has no relative error
    of its own)."""
    scale = np.abs(reference).max(axis=1, keepdims=True)
    return float(np.max(np.abs(actual - reference) / scale))


@pytest.mark.parametrize("cutoff, fs", DESIGNS)
@pytest.mark.parametrize("order", ORDERS)
def test_sections_match_scipy_butter(order, cutoff, fs):
    from scipy.signal import butter

    reference = butter(order, cutoff, fs=fs, output="sos")
    sos = butter_lowpass_sos(order, cutoff, fs)
    assert sos.shape == reference.shape == ((order + 1) // 2, 6)
    assert relative_to_rows(sos, reference) < 1e-12
    # Same arrangement: the section nearest the unit circle last, the gain in the first.
    np.testing.assert_array_equal(sos[1:, :3] == 1.0, reference[1:, :3] == 1.0)
    np.testing.assert_array_equal(sos[:, 3], 1.0)


@pytest.mark.parametrize("cutoff, fs", DESIGNS)
@pytest.mark.parametrize("order", ORDERS)
def test_steady_state_matches_scipy_sosfilt_zi(order, cutoff, fs):
    from scipy.signal import butter, sosfilt_zi

    reference = sosfilt_zi(butter(order, cutoff, fs=fs, output="sos"))
    zi = sos_steady_state(butter_lowpass_sos(order, cutoff, fs))
    assert zi.shape == reference.shape
    assert np.max(np.abs(zi - reference)) < 1e-12 * np.max(np.abs(reference))
    proc = WrenchProcessor(cutoff, 1 / fs, order, rated_force_N=660.0)
    np.testing.assert_array_equal(proc._zi, zi)


@pytest.mark.parametrize("cutoff, fs", [(1.0, 1000.0), (10.0, 1000.0), (200.0, 1000.0)])
@pytest.mark.parametrize("order", [1, 2, 5, 6])
def test_steady_state_is_exact_for_the_given_sections(order, cutoff, fs):
    """sos_steady_state against the steady state in exact rational arithmetic of the same
    (rounded) sections: to rounding, also at a low cutoff where sosfilt_zi is off by ~1e-12."""
    sos = butter_lowpass_sos(order, cutoff, fs)
    exact, scale = [], Fraction(1)
    for b0, b1, b2, _, a1, a2 in sos:
        b0, b1, b2, a1, a2 = map(Fraction, (b0, b1, b2, a1, a2))
        g = (b0 + b1 + b2) / (1 + a1 + a2)
        exact.append([float(scale * (b1 + b2 - (a1 + a2) * g)), float(scale * (b2 - a2 * g))])
        scale *= g
    exact = np.array(exact)
    assert np.max(np.abs(sos_steady_state(sos) - exact)) < 1e-15 * np.max(np.abs(exact))


@pytest.mark.parametrize("cutoff, fs", DESIGNS)
@pytest.mark.parametrize("order", ORDERS)
def test_filtered_random_signal_matches_scipy_sosfilt(order, cutoff, fs):
    """The processor on six random channels (tool angle 0, no bias: the filter alone) against
    scipy's sosfilt with scipy's design, started from sosfilt_zi times the first sample."""
    from scipy.signal import butter, sosfilt, sosfilt_zi

    rng = np.random.default_rng(order)
    x = rng.normal(size=(400, 6)) * [30.0, 20.0, 5.0, 1.0, 1.0, 0.5] + [10.0, -20.0, 0, 0, 0, 0]
    sos = butter(order, cutoff, fs=fs, output="sos")
    reference = sosfilt(sos, x, axis=0, zi=sosfilt_zi(sos)[:, :, None] * x[0])[0]
    proc = WrenchProcessor(cutoff, 1 / fs, order, rated_force_N=1e6)
    out = np.array([proc.process(k / fs, xk, 0.0) for k, xk in enumerate(x)])
    assert np.max(np.abs(out - reference)) < 1e-12 * np.max(np.abs(reference))


def test_avic_sim_and_the_nodes_do_not_import_scipy_signal():
    """scipy.signal costs 0.65-0.8 s of start-up; nothing on these paths imports it, nor any scipy
    subpackage but the two numba imports itself: the bare `scipy` (its version check, with
    scipy.version) and scipy.linalg (its BLAS check, when the first compiled function loads).
    The paths: `avic sim flat` (a short run, with the command's lazy imports), two nodes' modules."""
    code = ("import sys, avic_ros.nodes.impedance_controller, avic_hw_bridge.nodes.ft_sensor_driver\n"
            "from avic_sim.cli import main\n"
            "assert main(['sim', 'flat', '--duration', '0.005', '--json']) == 0\n"
            "print(sorted({'.'.join(m.split('.')[:2]) for m in sys.modules if m.startswith('scipy.') "
            "and not m.split('.')[1].startswith('_')} - {'scipy.linalg', 'scipy.version'}), file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stderr.strip().splitlines()[-1] == "[]", out.stderr[-1000:]
