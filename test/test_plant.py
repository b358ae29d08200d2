"""Plant: gravity pre-load, contact torques, tuned step response, time and state bookkeeping."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from avic_control.plant.robot import Plant
from avic_control.robot_model import PlanarArm
from avic_sim.pid_tuning import DEFAULT_POSES, STEP_RAD, arm_from_config, write_gains

ROBOT_YAML = Path(__file__).resolve().parents[1] / "config" / "robot.yaml"
ROW1, ROW17 = (np.array(p) for p in DEFAULT_POSES)  # Table 1, the ends of the task
PERIOD_NS = 1_000_000   # 1 ms


class FreeSpace:
    def force_on_tool(self, t, p):
        return np.zeros(2)


class Wall:
    """Spring half-space y < y_wall (tool pushed up when below it), k in N/m."""

    def __init__(self, y_wall, k=1e4):
        self.y_wall, self.k = y_wall, k

    def force_on_tool(self, t, p):
        return np.array([0.0, self.k * max(self.y_wall - p[1], 0.0)])


@pytest.fixture(scope="module")
def cfg():
    return yaml.safe_load(ROBOT_YAML.read_text())


def make(cfg, env=None, q0=ROW1):
    return Plant.from_config(cfg, arm_from_config(cfg["arm"]), FreeSpace() if env is None else env, q0, PERIOD_NS)


@pytest.mark.parametrize("q0", [ROW1, ROW17, np.array([0.0, 0.0, 0.0])])
def test_holds_still_at_rest_with_gravity_preload(cfg, q0):
    plant = make(cfg, q0=q0)
    g = plant.dynamics.gravity_torque(q0)
    np.testing.assert_allclose(plant.effort, g, atol=1e-12)
    np.testing.assert_allclose(plant.current, g / plant.motor.torque_per_ampere, atol=1e-12)
    drift = 0.0
    for _ in range(1000):  # 1 s
        plant.step(q0)
        drift = max(drift, np.max(np.abs(plant.q - q0)))
    assert drift < 1e-6
    np.testing.assert_allclose(plant.motor_voltage, plant.motor.resistance_ohm * plant.current, atol=1e-9)


def test_preload_in_contact_and_tool_force_consistent_with_effort(cfg):
    arm = arm_from_config(cfg["arm"])
    wall = Wall(arm.fk(ROW1)[1] + 0.001)  # tool starts 1 mm inside: 10 N
    plant = make(cfg, wall)
    f = plant.tool_force
    np.testing.assert_allclose(f, [0.0, 10.0], rtol=1e-9)
    for _ in range(300):
        plant.step(ROW1)
    assert np.max(np.abs(plant.q - ROW1)) < 1e-6
    # Static balance of eq. 13: tau = g - J^T f_tool.
    expected = plant.dynamics.gravity_torque(plant.q) - arm.jacobian(plant.q).T @ plant.tool_force
    np.testing.assert_allclose(plant.effort, expected, atol=1e-6)


def test_pushing_into_a_wall_settles_to_static_balance(cfg):
    arm = arm_from_config(cfg["arm"])
    plant = make(cfg, Wall(arm.fk(ROW1)[1]))  # touching, no force yet
    q_cmd = ROW1 + np.array([-0.004, 0.0, 0.0])  # joint 1 down: the tool presses on the wall
    for _ in range(1500):
        plant.step(q_cmd)
    f = plant.tool_force
    assert f[1] > 5.0 and np.max(np.abs(plant.qd)) < 1e-3
    expected = plant.dynamics.gravity_torque(plant.q) - arm.jacobian(plant.q).T @ f
    residual = plant.effort - expected  # what is left is H qdd + C qd + friction(qd)
    assert np.max(np.abs(residual)) < 0.06  # the Coulomb level, against ~5 N m of contact torque
    assert np.max(np.abs(arm.jacobian(plant.q).T @ f)) > 1.0


@pytest.mark.parametrize("q0", [ROW1, ROW17])
def test_step_response_meets_tuning_constraint(cfg, q0):
    plant = make(cfg, q0=q0)
    target = q0 + STEP_RAD
    q, v = [], []
    for _ in range(60):
        plant.step(target)
        q.append(plant.q.copy())
        v.append(plant.motor_voltage)
    rise = (np.array(q) - q0) / STEP_RAD
    overshoot = rise.max(axis=0) - 1.0
    assert np.all(overshoot <= 0.02)
    assert np.all(np.abs(rise[-1] - 1.0) < 0.05)  # settled within 5 % after 60 ms
    assert np.all(rise[9] > 0.9)  # 90 % within 10 ms: a loop of ~100 Hz
    assert np.max(np.abs(v)) < 0.8 * plant.motor.voltage_limit_v


def test_velocity_command_removes_the_hold_lag(cfg):
    rate = np.array([0.2, -0.2, 0.2])
    lags = []
    for with_velocity in (False, True):
        plant = make(cfg)
        for k in range(200):
            q_cmd = ROW1 + rate * k * 1e-3
            plant.step(q_cmd, rate if with_velocity else None)
        lags.append(np.abs(ROW1 + rate * 200e-3 - plant.q))
    # A held staircase lags its ramp by half a period on average; interpolation removes that.
    np.testing.assert_allclose(lags[0] - lags[1], 0.2 * 0.5e-3, rtol=0.2)


def test_time_is_index_times_period_and_state_restores(cfg):
    plant = make(cfg)
    q_cmd = ROW1 + 0.01
    for _ in range(777):
        plant.step(q_cmd)
    assert plant.t == 777 * 1e-3 and plant.step_index == 777
    snap, k = plant.state.copy(), plant.step_index
    assert snap.shape == (5 * 3,)
    np.testing.assert_array_equal(snap[:3], plant.q)
    np.testing.assert_array_equal(snap[6:9], plant.current)
    run = []
    for _ in range(50):
        plant.step(q_cmd - 0.02)
        run.append(plant.state.copy())
    plant.state = snap
    plant.step_index = k
    for expected in run:
        plant.step(q_cmd - 0.02)
        np.testing.assert_array_equal(plant.state, expected)


def test_from_config_rejects_wrong_shapes(cfg):
    arm = arm_from_config(cfg["arm"])
    bad = [
        ("friction", {**cfg["friction"], "viscous_Nms_rad": [0.01, 0.01]}, "viscous_Nms_rad"),
        ("servo", {**cfg["servo"], "kp": [1.0, 2.0, 3.0, 4.0]}, "kp"),
        ("servo", {**cfg["servo"], "anti_windup": [1.0, 2.0, 3.0]}, "anti_windup"),
        ("gravity_m_s2", [0.0, -9.81, 0.0], "gravity"),
        ("motor", {**cfg["motor"], "gear_ratio": [60, 60, 60]}, "scalar"),
    ]
    for key, value, match in bad:
        with pytest.raises(ValueError, match=match):
            Plant.from_config({**cfg, key: value}, arm, FreeSpace(), ROW1, PERIOD_NS)
    with pytest.raises(ValueError, match="q0"):
        Plant.from_config(cfg, arm, FreeSpace(), ROW1[:2], PERIOD_NS)
    four = PlanarArm.from_lengths([0.2] * 4, [0.2] * 4)
    with pytest.raises(ValueError, match="4 values"):
        Plant.from_config(cfg, four, FreeSpace(), np.zeros(4), PERIOD_NS)


def test_write_gains_replaces_only_the_servo_block(tmp_path, cfg):
    path = tmp_path / "robot.yaml"
    path.write_text(ROBOT_YAML.read_text())
    gains = {"kp": [1, 2, 3], "ki": [4, 5, 6], "kd": [0.1, 0.2, 0.3], "derivative_filter_s": 0.002,
             "anti_windup": 50}
    for _ in range(2):  # idempotent: the old comment goes with the old block
        write_gains(path, gains, "tuned by a test\nsecond line")
    text = path.read_text()
    assert text.count("# tuned by a test") == 1 and "avic tune-pid" not in text
    assert "# maxon DCX 35 L" in text  # other comments survive
    new = yaml.safe_load(text)
    assert new["servo"] == {**gains, "kd": [0.1, 0.2, 0.3]}
    assert {k: v for k, v in new.items() if k != "servo"} == {k: v for k, v in cfg.items() if k != "servo"}
