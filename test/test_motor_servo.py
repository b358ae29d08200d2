"""DcMotor (exact electrical step, stall current, no-load speed) and PidServo (PID, anti-windup)."""
import math

import numpy as np
import pytest

from avic_control.plant.motor import DcMotor
from avic_control.plant.servo import PidServo


def test_catalogue_values_and_derived_constants():
    m = DcMotor()
    assert m.torque_constant_nm_a * 1e3 * m.speed_constant_rpm_v == pytest.approx(30000 / math.pi, rel=1e-3)
    assert m.back_emf_constant == pytest.approx(60 / (2 * math.pi * 281.0))
    assert m.electrical_time_constant == pytest.approx(0.127e-3 / 0.317)
    assert m.reflected_inertia == pytest.approx(79.6e-7 * 3600)
    assert m.torque_per_ampere == pytest.approx(60 * 0.7 * 0.034)


def test_inconsistent_constants_and_bad_config_raise():
    with pytest.raises(ValueError, match="disagree"):
        DcMotor(speed_constant_rpm_v=250.0)
    with pytest.raises(ValueError, match="unknown motor parameter"):
        DcMotor.from_config({"resistance": 0.3})
    with pytest.raises(ValueError, match="scalar"):
        DcMotor.from_config({"resistance_ohm": [0.3, 0.3, 0.3]})
    with pytest.raises(ValueError, match="efficiency"):
        DcMotor(gear_efficiency=1.2)
    assert DcMotor.from_config({"gear_ratio": 100}).gear_ratio == 100.0


def test_current_step_is_exact_and_stall_current_is_v_over_r():
    m = DcMotor()
    v, tau_e = 2.0, m.electrical_time_constant
    for dt in (1e-5, 1e-4, 3e-3):  # exact whatever dt is against L/R ~ 0.4 ms
        i, i_mean = m.current_step(np.zeros(1), [v], [0.0], dt)
        np.testing.assert_allclose(i, v / m.resistance_ohm * (1 - math.exp(-dt / tau_e)), rtol=1e-12)
        mean = v / m.resistance_ohm * (1 - tau_e / dt * (1 - math.exp(-dt / tau_e)))
        np.testing.assert_allclose(i_mean, mean, rtol=1e-12)
    i = np.zeros(1)
    for _ in range(100):  # 10 ms = 25 L/R
        i, _ = m.current_step(i, [v], [0.0], 1e-4)
    np.testing.assert_allclose(i, v / m.resistance_ohm, rtol=1e-9)


def test_no_load_speed_is_v_over_kb():
    m = DcMotor()
    v, dt, qd, i = 24.0, 1e-4, np.zeros(1), np.zeros(1)
    damping = m.torque_per_ampere * m.back_emf_constant * m.gear_ratio / m.resistance_ohm  # N m s/rad
    mechanical = m.reflected_inertia / damping
    for _ in range(int(30 * mechanical / dt)):  # rotor only, no load, no friction
        i_next, i_mean = m.current_step(i, [v], qd, dt)
        qd = qd + dt * m.torque_per_ampere * i_mean / m.reflected_inertia
        i = i_next
    np.testing.assert_allclose(qd * m.gear_ratio, v / m.back_emf_constant, rtol=1e-6)
    assert qd[0] * m.gear_ratio * 30 / math.pi == pytest.approx(m.speed_constant_rpm_v * v, rel=1e-6)


def servo(**kw):
    args = dict(kp=[100.0, 100.0], ki=[1000.0, 1000.0], kd=[1.0, 1.0], derivative_filter_s=1e-3,
                anti_windup=100.0, voltage_limit=24.0, dt=1e-4)
    args.update(kw)
    return PidServo(**args)


def test_pid_terms():
    s = servo(ki=[0.0, 0.0], kd=[0.0, 0.0])
    np.testing.assert_allclose(s.update([0.01, -0.02], [0.0, 0.0]), [1.0, -2.0])
    # Integral: ki int e dt, exactly with forward Euler on a constant error.
    s = servo(kp=[0.0, 0.0], kd=[0.0, 0.0])
    for _ in range(100):
        v = s.update([0.01, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(v, [1000.0 * 0.01 * 99 * 1e-4, 0.0], rtol=1e-12)
    # Filtered derivative of a ramp e = r t settles at kd r.
    s = servo(kp=[0.0, 0.0], ki=[0.0, 0.0])
    rate = 0.5
    for k in range(200):
        v = s.update([rate * k * 1e-4, 0.0], [0.0, 0.0])
    assert v[0] == pytest.approx(1.0 * rate, rel=1e-6)


def test_output_saturates_and_back_calculation_bounds_integrator():
    e = 1.0  # rad: the output wants kp e = 100 V
    s = servo()
    no_aw = servo(anti_windup=0.0)
    for _ in range(20000):  # 2 s saturated
        v = s.update([e, e], [0.0, 0.0])
        no_aw.update([e, e], [0.0, 0.0])
    np.testing.assert_allclose(v, [24.0, 24.0])
    u_i = s.state[:2]
    # Back-calculation equilibrium: ki e + k_aw (V - u) = 0 -> u = V + ki e / k_aw.
    u_eq = 24.0 + 1000.0 * e / 100.0
    np.testing.assert_allclose(u_i + 100.0 * e, u_eq, rtol=1e-6)
    assert np.all(no_aw.state[:2] > 10 * u_i)  # without it the integrator winds up (2000 V)
    # After the error reverses, the servo leaves saturation at once; the wound-up one does not.
    for _ in range(50):
        v = s.update([-0.05, -0.05], [0.0, 0.0])
        v_no_aw = no_aw.update([-0.05, -0.05], [0.0, 0.0])
    assert np.all(v < 24.0) and np.all(v_no_aw == 24.0)


def test_state_is_one_vector_and_restores():
    buf = np.zeros(10)
    s = servo(state=buf[6:])
    assert np.shares_memory(s.state, buf)
    for k in range(30):
        s.update([0.01 * k, -0.003], [0.001, 0.0])
    snap = s.state.copy()
    a = [s.update([0.3, 0.1], [0.0, 0.0]).copy() for _ in range(5)]
    s.state = snap
    b = [s.update([0.3, 0.1], [0.0, 0.0]).copy() for _ in range(5)]
    np.testing.assert_array_equal(a, b)


def test_hold_preloads_output():
    s = servo()
    s.hold([1.5, -0.7])
    for _ in range(100):
        v = s.update([0.2, 0.3], [0.2, 0.3])
    np.testing.assert_allclose(v, [1.5, -0.7], atol=1e-15)


def test_bad_servo_parameters_raise():
    with pytest.raises(ValueError, match="ki"):
        servo(ki=[1.0])
    with pytest.raises(ValueError, match="anti_windup"):
        servo(anti_windup=2e4)
    with pytest.raises(ValueError, match=">= 0"):
        servo(kd=[-1.0, 0.0])
