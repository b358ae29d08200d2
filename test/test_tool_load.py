"""Tool gravity compensation: the weight of the tool after the wrist F/T sensor, measured by the
simulated sensor and removed by the F/T chain (avic_control.tool_load), in the batch run and in
ft_sensor_driver's tare.

Without compensation a sensor-frame tare cancels the weight at the tare pose only, and a flat run
with a 0.2 kg tool takes its weight for a tangential contact force; with compensation every
metric is that of a weightless tool."""
import math
import sys
import textwrap

import numpy as np
import pytest
import yaml

from avic_control.build import build_processor, build_sensor
from avic_control.scenario import ScenarioError, config_dir, load_scenario
from avic_control.tool_load import ToolLoad
from avic_sim.simulator import run, run_metrics
from avic_sim.sweep import flatten

G = (0.0, -9.81)
TOOL = {"robot.tool.mass_kg": 0.2, "robot.tool.com_m": [0.05, 0.01]}
W = 0.2 * 9.81  # N


def test_the_weight_in_the_sensor_frame_by_hand():
    tool = ToolLoad(0.2, (0.05, 0.01), G)
    # phi = 0: ft_sensor = base_link, the weight points down, T_z = c_x F_y - c_y F_x
    np.testing.assert_allclose(tool.wrench(0.0), [0.0, -W, 0.0, 0.0, 0.0, 0.05 * -W], atol=1e-15)
    # phi = 90 deg: the sensor's x axis points up, so the weight is along -x
    np.testing.assert_allclose(tool.wrench(math.pi / 2), [-W, 0.0, 0.0, 0.0, 0.0, -0.01 * -W], atol=1e-15)
    # phi = 210 deg: R(phi)^T (0, -W) = (-W sin phi, -W cos phi)
    phi = math.radians(210.0)
    fx, fy = -W * math.sin(phi), -W * math.cos(phi)
    np.testing.assert_allclose(tool.wrench(phi), [fx, fy, 0, 0, 0, 0.05 * fy - 0.01 * fx], atol=1e-15)
    assert ToolLoad(0.0, (0.05, 0.01), G).wrench(1.0) == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    for bad in ((-0.1, (0.0, 0.0), G), (0.2, (math.nan, 0.0), G), (0.2, (0.0,), G)):
        with pytest.raises(ValueError):
            ToolLoad(*bad)


@pytest.mark.parametrize("override, message", [
    ({"robot.tool.mass_kg": -1.0}, "robot.tool.mass_kg: must be >= 0"),
    ({"robot.tool.com_m": [1.0]}, "robot.tool.com_m: expected 2 values"),
    ({"sensor.gravity_compensation": "maybe"}, "sensor.gravity_compensation: expected true or false"),
])
def test_the_tool_and_the_compensation_are_validated_at_load(override, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario("flat", override)


def _tare_then_turn(compensate: bool, tare_angle: float, angles) -> np.ndarray:
    """Tare out of contact at tare_angle, then the base-frame wrench out of contact at each angle."""
    sc = load_scenario("flat", {**TOOL, "sensor.noise_std_N": 0.0, "sensor.bias": [0.4, -0.3, 0.0, 0.0, 0.0, 0.02],
                                "sensor.gravity_compensation": compensate})
    sensor, proc = build_sensor(sc), build_processor(sc)
    proc.tare([sensor.measure([0.0, 0.0], tare_angle) for _ in range(10)], [tare_angle] * 10)
    return np.array([proc.process(0.001 * k, sensor.measure([0.0, 0.0], phi), phi) for k, phi in enumerate(angles)])


@pytest.mark.parametrize("turn_deg", [0.0, 15.0, 45.0, 90.0, 180.0])
def test_a_tare_holds_at_every_pose_only_with_compensation(turn_deg):
    phi0 = 0.6   # rad, the tare pose
    phi = phi0 + math.radians(turn_deg)
    out = _tare_then_turn(False, phi0, [phi])[0]
    # Uncompensated: the tare removed R(phi0)^T m g in the sensor frame, so at phi the residual in
    # base_link is m g - R(phi - phi0) m g, of size 2 W sin(turn / 2).
    assert np.hypot(*out[:2]) == pytest.approx(2 * W * math.sin(math.radians(turn_deg) / 2), abs=1e-12)
    out = _tare_then_turn(True, phi0, [phi])[0]
    np.testing.assert_allclose(out, 0.0, atol=1e-12)   # the bias (0.4, -0.3, .., 0.02) and the weight both gone


def test_a_flat_run_with_a_heavy_tool_needs_compensation():
    weightless = run(load_scenario("flat"), duration=2.0, progress=False)
    heavy = run(load_scenario("flat", TOOL), duration=2.0, progress=False)
    bare = run(load_scenario("flat", {**TOOL, "sensor.gravity_compensation": False}), duration=2.0, progress=False)
    m_weightless, m_heavy, m_bare = (_numbers(run_metrics(r)) for r in (weightless, heavy, bare))
    assert m_heavy.keys() == m_weightless.keys()
    for key, value in m_weightless.items():
        assert m_heavy[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    # Uncompensated, the controller reads the weight as a contact force: at step 0 (the same pose
    # and sensor noise) the measured force is the weightless run's + m g ...
    np.testing.assert_allclose(bare.wrench[0, :2] - weightless.wrench[0, :2], [0.0, -W], atol=1e-12)
    # ... and the tangential axis, tracking 0 N against a phantom 2 N, drives the tool along the wall.
    assert m_bare["position.rms_error_m"] > 50 * m_weightless["position.rms_error_m"]
    assert m_bare["force.rms_error_N"] > 10 * m_weightless["force.rms_error_N"]


def _numbers(metrics: dict) -> dict:
    """The metrics' numbers by dotted key (avic_sim.sweep.flatten), wall-clock speed left out."""
    return {k: v for k, v in flatten(metrics).items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "real_time_factor"}


def test_the_driver_tares_with_the_weight_at_the_tare_pose(ros_processes, tmp_path):
    """ft_sensor_driver pairs each raw sample with its joint state; ~/tare then subtracts the
    weight at each sample's own pose, so the /wrench at another pose is the contact force."""
    for compensate in (True, False):
        scenario = yaml.safe_load((config_dir() / "scenarios" / "flat.yaml").read_text())
        scenario["robot"] = {"tool": {"mass_kg": 0.2, "com_m": [0.05, 0.01]}}
        scenario["sensor"].update(noise_std_N=0.0, bias=[0.4, -0.3, 0.0, 0.0, 0.0, 0.02],
                                  gravity_compensation=compensate)
        path = tmp_path / f"heavy_{compensate}.yaml"
        path.write_text(yaml.safe_dump(scenario))
        code = textwrap.dedent(f"""
            import math
            import numpy as np
            import rclpy
            from std_srvs.srv import Trigger
            from avic_control.build import build_sensor
            from avic_hw_bridge.nodes.ft_sensor_driver import FtSensorDriver
            from avic_ros.messages import joint_state, wrench_array, wrench_stamped

            rclpy.init(args=["--ros-args", "-p", "scenario:={path}", "-p", "use_sim_time:=false",
                             "-p", "tare_samples:=10"])
            node = FtSensorDriver()
            sent = []
            node.pub.publish = sent.append
            sensor = build_sensor(node.scenario)
            q_tare, q_later = np.array([0.3, 0.2, 0.1]), np.array([-0.5, 1.4, 0.9])   # tool angles 0.6, 1.8 rad

            def step(k, q):
                ns = k * 1_000_000
                node.on_joints(joint_state(ns, q, np.zeros(3), np.zeros(3)))
                node.on_raw(wrench_stamped(ns, sensor.measure([0.0, 0.0], float(np.sum(q))), "ft_sensor"))

            for k in range(10):
                step(k, q_tare)
            reply = node.on_tare(Trigger.Request(), Trigger.Response())
            assert reply.success, reply.message
            for k in range(10, 20):
                step(k, q_later)
            print("wrench", *wrench_array(sent[-1]).tolist())
            node.destroy_node()
        """)
        proc = ros_processes.start(f"driver_{compensate}", [sys.executable, "-c", code])
        assert proc.wait(60) == 0, proc.stderr()[-3000:]
        wrench = np.array([float(v) for v in proc.stdout().split("wrench", 1)[1].split()])
        if compensate:
            np.testing.assert_allclose(wrench, 0.0, atol=1e-9)
        else:   # the weight the tare took at 0.6 rad, seen from 1.8 rad
            assert np.hypot(*wrench[:2]) == pytest.approx(2 * W * math.sin(1.2 / 2), rel=1e-9)
