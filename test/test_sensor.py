"""Simulated F/T sensor: frame rotation, bias, noise determinism, saturation."""
import math

import numpy as np
import pytest

from avic_control.plant.sensor import NOISE_BLOCK, FtSensorModel, sensor_sample
from avic_control.tool_load import ToolLoad


def noiseless(bias=np.zeros(6), rated=660.0):
    return FtSensorModel(0.0, bias, seed=1, rated_force_N=rated)


def sample_reference(f_tool, phi, bias, weight, noise, rated):
    """sensor_sample in numpy: bias + [R(phi)^T f_tool, 0 x 4] + weight + [noise (3,), 0 x 3],
    the force channels clipped."""
    c, s = math.cos(phi), math.sin(phi)
    R = np.array([[c, -s], [s, c]])
    raw = (bias + np.concatenate([R.T @ np.asarray(f_tool), np.zeros(4)]) + np.asarray(weight)
           + np.concatenate([noise, np.zeros(3)]))
    raw[:3] = np.clip(raw[:3], -rated, rated)
    return raw


def assert_close_to(actual, reference, rel=1e-12):
    """max |actual - reference| <= rel max |reference|."""
    error = np.max(np.abs(actual - reference))
    assert error <= rel * np.max(np.abs(reference)), (error, actual, reference)


def test_sensor_sample_matches_its_reference_on_random_inputs():
    """The kernel on 200 random forces, tool angles, biases, planar tool weights (Fz = Tx = Ty =
    0), noise blocks and rated ranges (each force channel clips in some)."""
    rng = np.random.default_rng(0)
    clipped = np.zeros(3, dtype=int)
    for _ in range(200):
        f_tool, phi = rng.normal(size=2) * 80.0, rng.uniform(-2 * math.pi, 2 * math.pi)
        bias = rng.normal(size=6) * [2.0, 2.0, 2.0, 0.1, 0.1, 0.1]
        fx, fy, tz = rng.normal(size=3) * [8.0, 8.0, 0.5]
        weight = (fx, fy, 0.0, 0.0, 0.0, tz)
        noise, i = rng.normal(size=30) * 20.0, 3 * int(rng.integers(10))
        rated = rng.uniform(10.0, 200.0)
        raw = np.empty(6)
        sensor_sample(f_tool, phi, bias, weight, noise, i, rated, raw)
        reference = sample_reference(f_tool, phi, bias, weight, noise[i:i + 3], rated)
        assert_close_to(raw, reference)
        clipped += np.abs(raw[:3]) == rated
    assert np.all(clipped > 5) and np.all(clipped < 150), clipped


def test_measure_draws_the_seed_stream_three_per_sample_in_order():
    """measure() over 2.5 noise blocks with a tool, against sample_reference on
    default_rng(seed).standard_normal((N, 3)) times the std: the same stream, sample by sample."""
    tool = ToolLoad(0.8, (0.01, 0.06), (0.0, -9.81))
    bias = np.array([1.0, -2.0, 0.5, 0.01, -0.02, 0.03])
    sensor = FtSensorModel(0.3, bias, seed=5, rated_force_N=60.0, tool=tool)
    n = 5 * NOISE_BLOCK // 2
    noise = 0.3 * np.random.default_rng(5).standard_normal((n, 3))
    rng = np.random.default_rng(1)
    for k in range(n):
        f_tool, phi = rng.normal(size=2) * 40.0, rng.uniform(-math.pi, math.pi)
        reference = sample_reference(f_tool, phi, bias, tool.wrench(phi), noise[k], 60.0)
        assert_close_to(sensor.measure(f_tool, phi), reference)


def test_force_is_expressed_in_the_rotated_sensor_frame():
    # Tool angle 90 deg: the sensor x axis is the base y axis, so a base +y force reads +Fx.
    raw = noiseless().measure([0.0, 20.0], math.pi / 2)
    np.testing.assert_allclose(raw, [20.0, 0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)
    phi = 1.7  # Table 1 row 1: sum(q) = -0.85 + 2.16 + 0.39
    raw = noiseless().measure([-20.0, 3.0], phi)
    c, s = math.cos(phi), math.sin(phi)
    np.testing.assert_allclose(raw[:2], [c * -20.0 + s * 3.0, -s * -20.0 + c * 3.0])
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(R @ raw[:2], [-20.0, 3.0])  # rotating back recovers f_tool
    assert raw[2:].tolist() == [0.0] * 4


def test_bias_is_added_on_every_channel():
    bias = np.array([1.0, -2.0, 0.5, 0.01, -0.02, 0.03])
    np.testing.assert_allclose(noiseless(bias).measure([0.0, 0.0], 0.3), bias)


def test_same_seed_same_sequence_and_noise_statistics():
    a = FtSensorModel(0.02, np.zeros(6), seed=1, rated_force_N=660.0)
    b = FtSensorModel(0.02, np.zeros(6), seed=1, rated_force_N=660.0)
    c = FtSensorModel(0.02, np.zeros(6), seed=2, rated_force_N=660.0)
    seq_a = np.array([a.measure([0.0, -20.0], 1.7) for _ in range(5000)])
    seq_b = np.array([b.measure([0.0, -20.0], 1.7) for _ in range(5000)])
    seq_c = np.array([c.measure([0.0, -20.0], 1.7) for _ in range(5000)])
    np.testing.assert_array_equal(seq_a, seq_b)
    assert not np.array_equal(seq_a, seq_c)
    clean = noiseless().measure([0.0, -20.0], 1.7)
    noise = seq_a - clean
    assert noise[:, :3].std(axis=0) == pytest.approx([0.02] * 3, rel=0.05)
    assert np.all(noise[:, 3:] == 0.0)  # torque channels carry bias only


def test_saturates_at_the_rated_force():
    raw = noiseless(rated=100.0).measure([250.0, -30.0], 0.0)
    np.testing.assert_allclose(raw[:2], [100.0, -30.0])


@pytest.mark.parametrize("kwargs, match", [
    ({"noise_std_N": -1.0}, "noise_std_N"),
    ({"bias": np.zeros(3)}, "6 entries"),
    ({"rated_force_N": 0.0}, "rated_force_N"),
])
def test_validation(kwargs, match):
    args = {"noise_std_N": 0.0, "bias": np.zeros(6), "seed": 0, "rated_force_N": 660.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        FtSensorModel(**args)
