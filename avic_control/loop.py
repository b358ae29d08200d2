"""The closed loop of one scenario, built from the same pieces the ROS nodes wrap.

One control step k at t_k (docs/conventions.md), in the order of the ROS graph:
  plant_sim            raw wrench + joint state at t_k
  ft_sensor_driver     bias, saturation, rotation to base_link, low-pass  -> /wrench
  impedance_controller f_e = -f_tool, x_c(t_k)                            -> /commanded_pose
  ik_resolver          q_cmd(t_k) by DLS (+ null-space avoidance)         -> /joint_command
  plant_sim            holds q_cmd over [t_k, t_k+1)
Every piece comes from its builder (build.py), the one each node calls at start, so a lockstep
ROS run and `avic sim` compute the same numbers.

Two ways through the same step: `ClosedLoop.step` calls the pieces one after the other, as the
nodes do; `ClosedLoop.fill` (the batch simulator's) runs many steps in one compiled call,
`run_steps`, which calls the pieces' own kernels in the same order with the same arguments. It
takes only the force loop's normal path (a finite, fresh wrench under the force limit, nothing
to rebase) and the compiled contact model; any other step, and the first, goes through `step`.
test_loop checks that both give the same numbers bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from operator import attrgetter

import numpy as np

from avic_control.build import (IK_METHODS, build_controller, build_ik, build_plant, build_processor,
                                build_sensor)
from avic_control.force_loop import MODES, ForceLoop
from avic_control.ft_processing import filter_step, sample_check
from avic_control.impedance import avic_step, pbic_step
from avic_control.jit import kernel
from avic_control.plant.environment import contact_force
from avic_control.plant.robot import integrate
from avic_control.plant.sensor import sensor_sample
from avic_control.redundancy import clik_step, joint_rate
from avic_control.robot_model import angle_sum, tip, tool_angle
from avic_control.scenario import Scenario
from avic_control.timebase import seconds
from avic_control.tool_load import tool_weight

DONE, NEEDS_STEP, PLANT_FAILED = 0, 1, 2
"""run_steps' outcome: every step taken; step k needs ClosedLoop.step; the plant failed at k."""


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
        self.xi = seconds(self.period_ns)      # the control period (s) the kernels take
        self.plant = build_plant(scenario, environment)
        self.sensor = build_sensor(scenario)
        self.processor = build_processor(scenario)
        self.controller = build_controller(scenario, controller)
        self.force_loop = ForceLoop(self.controller)
        self.ik = build_ik(scenario, ik)
        self.ik.reset(self.plant.q)
        self._plant_args = self.plant.compiled_args()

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
        qd_cmd = joint_rate(q_cmd, q_prev, self.xi)
        sample = Sample(t, q, plant.qd.copy(), plant.effort, f_true, raw, wrench,
                        out.f_d, out.x_c, q_cmd, out.psi, out.mode)
        plant.step(q_cmd, qd_cmd)
        return sample

    # --- many steps in one compiled call ----------------------------------------------------
    def run(self, steps: int) -> dict:
        """`steps` steps from where the loop is, step() then fill(): a column per Sample field, one
        row a step (mode as objects)."""
        first = self.step()
        cols = {name: np.empty((steps, *np.shape(value)), dtype=object if name == "mode" else float)
                for name, value in vars(first).items()}
        for name, col in cols.items():
            col[0] = getattr(first, name)
        self.fill(cols, 1, steps)
        return cols

    def fill(self, cols: dict, start: int, stop: int) -> None:
        """Steps start..stop-1 into rows start..stop-1 of `cols` (a preallocated column per Sample
        field, the mode as its string): by run_steps while the steps take the normal path,
        by step() for any that does not (module docstring). Each piece hands run_steps its state
        (compiled_args) and takes back what step() would have left in it (absorb_compiled)."""
        k = start
        fields, columns = attrgetter(*cols), list(cols.values())
        while k < stop:
            if self._plant_args is not None and self.force_loop.x_c is not None:
                k = self._run_compiled(cols, k, stop)
            if k < stop:
                for col, value in zip(columns, fields(self.step())):
                    col[k] = value
                k += 1

    def _run_compiled(self, cols: dict, start: int, stop: int) -> int:
        """run_steps from start to at most stop, each piece's state taken back; where it stopped."""
        plant, sensor, proc, loop, ctrl, ik = (self.plant, self.sensor, self.processor, self.force_loop,
                                               self.controller, self.ik)
        codes = np.empty(stop - start, dtype=np.int64)
        force_error, flags = np.empty(2), np.zeros(2)
        k, noise_next, outcome = run_steps(
            start, stop, plant.step_index, self.period_ns,
            sensor.compiled_args(), proc.compiled_args(), loop.compiled_args(), ctrl.compiled_args(),
            ik.compiled_args(), self._plant_args,
            (cols["t"], cols["q"], cols["qd"], cols["effort"], cols["f_tool_true"], cols["raw_wrench"],
             cols["wrench"], cols["f_d"], cols["x_c"], cols["q_cmd"], cols["psi"], codes),
            force_error, flags)
        done = k - start
        if done:
            cols["mode"][start:k] = np.array(MODES)[codes[:done]]
            sensor.absorb_compiled(noise_next)
            proc.absorb_compiled(done, cols["t"][k - 1], flags[0], cols["wrench"][k - 1])
            loop.absorb_compiled(cols["t"][k - 1], MODES[codes[done - 1]], cols["x_c"][k - 1])
            ctrl.absorb_compiled(force_error, codes[done - 1] == 0)
            ik.absorb_compiled(cols["q_cmd"][k - 1])
            plant.absorb_compiled(done)
        if outcome == PLANT_FAILED:
            raise np.linalg.LinAlgError(f"mass matrix not positive definite at substep {int(flags[1]) - 1}")
        return k


@kernel
def run_steps(start, stop, step0, period_ns, sensor, processor, force_loop, controller, ik, plant,
              cols, force_error, flags):
    """ClosedLoop.step for steps start..stop-1 (rows of cols; plant step step0 at start), the
    pieces' kernels called in step()'s order with step()'s arguments. Stops before a step that
    is not the normal path (NEEDS_STEP: a new noise block, a non-finite sample, a dropout, a
    non-finite wrench, |f| above the force limit, a paused loop) or after a plant failure
    (PLANT_FAILED, the substep + 1 in flags[1]); returns (the next row, the sensor's next noise
    index, the outcome). sensor, processor, force_loop, controller, ik and plant are the
    pieces' compiled_args() (FtSensorModel, WrenchProcessor, ForceLoop, the impedance law,
    IkResolver, Plant), in the order their docstrings give; the states in them are updated in
    place (the IK's in ik[0], a copy). flags[0] is the last sample's saturation flag,
    force_error the last step's f_e - f_d. xi, the impedance law's sampling period
    seconds(period_ns), is the control period (s) every piece's kernel takes (ClosedLoop builds
    them all from one scenario).
    """
    s_bias, noise, i_noise, s_rated, s_tool, s_has_tool = sensor
    (p_bias, sos, zi, z, p_rated, p_tool, p_has_tool, restart, last_t, dropout_s) = processor
    f_d, force_limit, paused = force_loop
    (adaptive, c_state, M, B, K, k_e_nominal, K_free, gamma, delta_x_e, threshold, xi, start_xy, velocity,
     normal) = controller
    q_ik, lengths, limits, kappa, lambda_max, k1 = ik
    (p_state, voltage, h, substeps, servo, elec, dynamics, extra, contact, work, kt, arm_lengths) = plant
    (t_col, q_col, qd_col, effort_col, f_true_col, raw_col, wrench_col, f_d_col, x_c_col, q_cmd_col,
     psi_col, codes) = cols
    n = q_ik.size
    f_true, raw, y, z_next = np.empty(2), np.empty(6), np.empty(6), np.empty(z.size)
    f_e = np.empty(2)
    for k in range(start, stop):
        step = step0 + k - start
        t = (step * period_ns) / 1e9
        q = p_state[:n]
        phi = angle_sum(q)
        # plant_sim: the true force at t_k, the raw sample (FtSensorModel.measure)
        if i_noise == noise.size or paused:
            return k, i_noise, NEEDS_STEP
        px, py = tip(q, arm_lengths)
        f_true[0], f_true[1] = contact_force(contact[0], contact[1], contact[2], contact[3],
                                             step * xi, px, py)
        weight = tool_weight(s_tool, phi) if s_has_tool else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        sensor_sample(f_true, phi, s_bias, weight, noise, i_noise, s_rated, raw)
        # ft_sensor_driver (WrenchProcessor.process)
        finite, saturated = sample_check(raw, phi, p_rated)
        if not finite or t - last_t > dropout_s:
            return k, i_noise, NEEDS_STEP
        weight = tool_weight(p_tool, phi) if p_has_tool else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        if not restart:
            z_next[:] = z
        filter_step(raw, p_bias, weight, phi, sos, zi, restart, z_next, y)
        # impedance_controller (ForceLoop.step, normal path)
        fx, fy = y[0], y[1]
        if not (math.isfinite(fx) and math.isfinite(fy)):
            return k, i_noise, NEEDS_STEP
        force = math.hypot(fx, fy)
        if force > force_limit:
            return k, i_noise, NEEDS_STEP
        i_noise += 3
        z[:] = z_next
        restart = False
        last_t = t
        flags[0] = saturated
        t_col[k] = t
        q_col[k] = q
        qd_col[k] = p_state[n:2 * n]
        for j in range(n):
            effort_col[k, j] = kt * p_state[2 * n + j]
        f_true_col[k] = f_true
        raw_col[k] = raw
        wrench_col[k] = y
        f_d_col[k] = f_d
        x_c = x_c_col[k]
        if adaptive:
            contact_now = avic_step(c_state, -fx, -fy, f_d[0], f_d[1], start_xy, velocity, normal, t, delta_x_e,
                                    M, B, K_free, gamma, threshold, xi, x_c, f_e)
            psi_col[k, 0], psi_col[k, 1] = c_state[4], c_state[5]
        else:
            pbic_step(c_state, -fx, -fy, f_d[0], f_d[1], start_xy, velocity, normal, t, k_e_nominal,
                      M, B, K, xi, x_c, f_e)
            contact_now = force >= 1.0
            psi_col[k, 0], psi_col[k, 1] = 0.0, 0.0
        codes[k - start] = 0 if contact_now else 1
        force_error[0], force_error[1] = f_e[0], f_e[1]
        # ik_resolver
        q_cmd = q_cmd_col[k]
        clik_step(q_ik, x_c, lengths, limits, kappa, lambda_max, k1, xi, q_cmd)
        qd_cmd = joint_rate(q_cmd, q_ik, xi)
        q_ik[:] = q_cmd
        # plant_sim: hold q_cmd over [t_k, t_k+1)
        failed = integrate(p_state, voltage, q_cmd, qd_cmd, step * xi, h, 0, substeps, servo, elec,
                           dynamics, extra, contact, True, (0.0, 0.0), work)
        if failed:
            flags[1] = failed
            return k + 1, i_noise, PLANT_FAILED
    return stop, i_noise, DONE
