"""From a scenario to the objects each node runs: one builder per piece of the loop.

A node calls the builder of its piece at start, and ClosedLoop (loop.py) calls them all, so a
lockstep ROS run and `avic sim` compute the same numbers. Each builder warms its piece's
compiled kernels up (jit.warm_up), so no node stalls at its first message. Stability of gamma is not checked
here: whoever runs a loop calls stability.check_gamma (the simulator, impedance_controller).
"""
from __future__ import annotations

import numpy as np

from avic_control.ft_processing import WrenchProcessor
from avic_control.impedance import AdaptiveImpedance, ClassicalImpedance
from avic_control.jit import warm_up
from avic_control.plant.robot import Plant
from avic_control.plant.sensor import FtSensorModel
from avic_control.redundancy import IkResolver, joint_rate
from avic_control.robot_model import tool_angle
from avic_control.scenario import Scenario, build_arm, build_environment
from avic_control.tool_load import ToolLoad
from avic_control.trajectory import SurfaceTask

CONTROLLERS = ("avic", "classical")
IK_METHODS = ("dls", "dls-sa")


def build_task(scenario: Scenario) -> SurfaceTask:
    tr = scenario.trajectory
    return SurfaceTask.create(tr["start_m"], tr["velocity_m_s"], scenario.surface["normal"],
                              scenario.force["desired_N"])


def build_ik(scenario: Scenario, method: str) -> IkResolver:
    ik = scenario.ik
    resolver = IkResolver(build_arm(scenario), method=method, kappa=ik["kappa_m"],
                          lambda_max=ik["lambda_max_m"], k1=ik["k1"], period_ns=scenario.period_ns)
    warm_up(resolver, "step", resolver.arm.fk(resolver.q))
    joint_rate(resolver.q, resolver.q, resolver.xi)   # its kernel too: sent with every command
    resolver.arm.manipulability(resolver.q)   # and ik_resolver's ~/manipulability (6 ms at a cold first call)
    return resolver


def initial_configuration(scenario: Scenario) -> np.ndarray:
    """Joint angles that put the tool on the start point, found by DLS from q_seed."""
    tr = scenario.trajectory
    return build_ik(scenario, "dls").solve(tr["start_m"], tr["q_seed_rad"])


def build_plant(scenario: Scenario, environment=None) -> Plant:
    env = build_environment(scenario) if environment is None else environment
    return Plant.from_config(scenario.robot, build_arm(scenario), env, initial_configuration(scenario),
                             period_ns=scenario.period_ns)


def build_tool_load(scenario: Scenario) -> ToolLoad:
    tool = scenario.robot["tool"]
    return ToolLoad(tool["mass_kg"], tuple(tool["com_m"].tolist()), tuple(map(float, scenario.robot["gravity_m_s2"])))


def build_sensor(scenario: Scenario) -> FtSensorModel:
    s = scenario.sensor
    sensor = FtSensorModel(noise_std_N=s["noise_std_N"], bias=s["bias"], seed=s["seed"],
                           rated_force_N=s["rated_force_N"], tool=build_tool_load(scenario))
    warm_up(sensor, "measure", np.zeros(2), 0.0)
    tool_angle(np.zeros(1))   # its kernel too: plant_sim takes the tool angle of every step
    return sensor


def build_processor(scenario: Scenario) -> WrenchProcessor:
    """The F/T chain; it removes the tool's weight (robot.tool) if sensor.gravity_compensation."""
    s = scenario.sensor
    processor = WrenchProcessor(cutoff_hz=s["cutoff_hz"], period_s=scenario.period_s,
                                rated_force_N=s["rated_force_N"],
                                tool=build_tool_load(scenario) if s["gravity_compensation"] else None)
    warm_up(processor, "process", 0.0, np.zeros(6), 0.0)
    tool_angle(np.zeros(1))   # its kernel too: ft_sensor_driver takes that of every joint state
    return processor


def build_controller(scenario: Scenario, kind: str):
    """The outer loop (impedance.py); gamma unchecked (stability.check_gamma)."""
    task = build_task(scenario)
    period_ns = scenario.period_ns
    if kind == "classical":
        c = scenario.classical
        controller = ClassicalImpedance(task, c["M"], c["B"], c["K"], c["k_e_nominal"], period_ns=period_ns)
    elif kind == "avic":
        a = scenario.avic
        controller = AdaptiveImpedance(task, a["M"], a["B"], a["K_free"], a["gamma"], a["delta_x_e_m"],
                                       contact_threshold=scenario.force["contact_threshold_N"], period_ns=period_ns)
    else:
        raise ValueError(f"unknown controller {kind!r}: use one of {', '.join(CONTROLLERS)}")
    warm_up(controller, "step", 0.0, (0.0, 0.0), task.desired_wrench())
    return controller
