"""Simulated F/T sensor: frame rotation, bias, noise determinism, saturation."""
import math

import numpy as np
import pytest

from avic_control.plant.sensor import FtSensorModel


def noiseless(bias=np.zeros(6), rated=660.0):
    return FtSensorModel(0.0, bias, seed=1, rated_force_N=rated)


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
