"""The closed loop of one scenario, built from the same pieces the ROS nodes wrap.

One control step k at t_k (docs/conventions.md), in the order of the ROS graph:
  plant_sim            raw wrench + joint state at t_k
  ft_sensor_driver     bias, saturation, rotation to base_link, low-pass  -> /wrench
  impedance_controller f_e = -f_tool, x_c(t_k)                            -> /commanded_pose
  ik_resolver          q_cmd(t_k) by DLS (+ null-space avoidance)         -> /joint_command
  plant_sim            holds q_cmd over [t_k, t_k+1)
Every piece comes from its builder (build.py), the one each node calls at start, so a lockstep
ROS run and `avic sim` compute the same numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avic_control.build import (IK_METHODS, build_controller, build_ik, build_plant, build_processor,
                                build_sensor)
from avic_control.force_loop import ForceLoop
from avic_control.redundancy import joint_rate
from avic_control.robot_model import tool_angle
from avic_control.scenario import Scenario
from avic_control.topics import seconds


@dataclass
class Sample:
    """What one control step produced (the data the nodes publish)."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray
    f_tool_true: np.ndarray
    raw_wrench: np.ndarray
    wrench: np.ndarray
    f_d: np.ndarray
    x_c: np.ndarray
    q_cmd: np.ndarray
    psi: np.ndarray
    mode: str


class ClosedLoop:
    """plant_sim -> ft_sensor_driver -> impedance_controller -> ik_resolver, in one process.
    AVIC's gamma is not checked here: whoever runs the loop calls stability.check_gamma."""

    def __init__(self, scenario: Scenario, controller: str = "avic", ik: str = "dls", environment=None):
        if ik not in IK_METHODS:
            raise ValueError(f"unknown IK method {ik!r}: use one of {', '.join(IK_METHODS)}")
        self.scenario = scenario
        self.controller_kind = controller
        self.ik_method = ik
        self.period_ns = scenario.period_ns
        self.plant = build_plant(scenario, environment)
        self.sensor = build_sensor(scenario)
        self.processor = build_processor(scenario)
        self.controller = build_controller(scenario, controller)
        self.force_loop = ForceLoop(self.controller)
        self.ik = build_ik(scenario, ik)
        self.ik.reset(self.plant.q)

    @property
    def stamp_ns(self) -> int:
        return self.plant.step_index * self.period_ns

    def step(self) -> Sample:
        """One control step in the order of the module docstring; the Sample holds new arrays.

        tool_force, effort and the IK's command are new arrays each call (IkResolver.step
        replaces its state, it never writes into it), so only the plant's q and qd are copied.
        """
        plant = self.plant
        t = seconds(self.stamp_ns)
        q = plant.q.copy()
        phi = tool_angle(q)
        f_true = plant.tool_force
        raw = self.sensor.measure(f_true, phi)
        wrench = self.processor.process(t, raw, phi)
        out = self.force_loop.step(t, wrench)
        q_prev = self.ik.q
        q_cmd = self.ik.step(out.x_c)
        qd_cmd = joint_rate(q_cmd, q_prev, self.scenario.period_s)
        sample = Sample(t, q, plant.qd.copy(), plant.effort, f_true, raw, wrench,
                        out.f_d, out.x_c, q_cmd, out.psi, out.mode)
        plant.step(q_cmd, qd_cmd)
        return sample
