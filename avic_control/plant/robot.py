"""The simulated robot: arm dynamics (eq. 13) + DC motors + PID joint servos + contact.

One control step (docs/conventions.md) holds the command over [t_k, t_k+1) and integrates
`substeps` fixed physics steps h = xi / substeps, xi = seconds(period_ns) the control period.
Each substep: the PID reads q and outputs the motor voltage; the armature current is advanced exactly with qd held
(DcMotor.current_step) and its mean over the step drives the joint; the environment
gives the force on the tool at the current tool position; then semi-implicit (symplectic)
Euler, qd += h qdd, q += h qd.

Why symplectic Euler and not RK4: one dynamics evaluation per substep instead of four, it keeps
the energy of the conservative arm bounded (no drift) and the stiff electrical part is solved
exactly, while the remaining inputs - the PID's sampled output, voltage saturation, the
contact spring switching on and off - are not smooth, which would take RK4's order away
anyway. At h = 0.1 ms the fastest mechanical mode (servo or contact, a few hundred rad/s)
has h omega ~ 0.03.

Cost: the substeps of one control period run in one compiled call, `integrate` (see
avic_control.jit.py), built from the models' own kernels (servo.pid_update, dynamics.link_angles
and .accelerations, environment.contact_force): on 3-vectors the per-call overhead of numpy
or of plain-Python floats, not the arithmetic, would be the cost (bench/RESULTS.md, "Cost of
the plant's substeps"). An environment other than
avic_control.plant.environment's (any object with force_on_tool) is called from Python once per
substep, between one-substep calls of the same kernel.
"""
from __future__ import annotations

import copy

import numpy as np

from avic_control.jit import kernel
from avic_control.plant.dynamics import ArmDynamics, accelerations, link_angles
from avic_control.plant.environment import contact_force
from avic_control.plant.motor import DcMotor
from avic_control.plant.servo import PidServo, pid_update
from avic_control.robot_model import PlanarArm, tip
from avic_control.timebase import seconds

SERVO_KEYS = ("kp", "ki", "kd", "derivative_filter_s", "anti_windup")


@kernel
def integrate(state, voltage, q_cmd, qd_cmd, t0, h, k_first, k_last, servo, elec, dynamics, extra,
              contact, use_contact, f_tool, work):
    """Substeps k_first..k_last-1 of a control period from t0 (s), in place on `state`.

    state = [q, qd, i, u_I, x] (Plant.state); the servo reference is q_cmd + qd_cmd k h.
    servo: PidServo.kernel_args; elec = (tau_v, tau_qd, tau_i, i_v, i_qd, i_i), the exact
    armature step as [tau_mean; i_next] = (tau_v, i_v) V + (tau_qd, i_qd) qd + (tau_i, i_i) i
    per joint; dynamics: tuple(DynamicsConstants); extra: reflected rotor inertia; contact:
    (geometry, times, k_e, ramps) of environment.contact_force, used if use_contact, else the force
    on the tool is f_tool = (fx, fy) throughout; work: (n + 10, n) buffer. Each substep: PID ->
    voltage, exact current step (mean current -> torque), contact force at fk(q), eq. 13,
    then symplectic Euler qd += h qdd, q += h qd. Returns 0, or k + 1 if H was not positive
    definite at substep k.
    """
    n = q_cmd.size
    q, qd, i = state[:n], state[n:2 * n], state[2 * n:3 * n]
    u_i, x = state[3 * n:4 * n], state[4 * n:]
    tau_v, tau_qd, tau_i, i_v, i_qd, i_i = elec
    ref, tau, phi, c, s, qdd = work[0], work[1], work[2], work[3], work[4], work[5]
    lengths = dynamics[2]  # DynamicsConstants.lengths
    fx, fy = f_tool
    for k in range(k_first, k_last):
        for j in range(n):
            ref[j] = qd_cmd[j] * (k * h) + q_cmd[j]
        pid_update(u_i, x, ref, q, servo[0], servo[1], servo[2], servo[3], servo[4], voltage)
        for j in range(n):
            tau[j] = tau_qd * qd[j] + tau_i * i[j] + tau_v * voltage[j]
            i[j] = i_qd * qd[j] + i_i * i[j] + i_v * voltage[j]
        link_angles(q, phi, c, s)
        if use_contact:
            px = py = 0.0
            for j in range(n):
                px += c[j] * lengths[j]
                py += s[j] * lengths[j]
            fx, fy = contact_force(contact[0], contact[1], contact[2], contact[3], t0 + k * h, px, py)
        if not accelerations(phi, c, s, qd, tau, fx, fy, extra, dynamics, work[10:], work[6:10], qdd):
            return k + 1
        for j in range(n):
            qd[j] += h * qdd[j]
        for j in range(n):
            q[j] += h * qd[j]
    return 0


def _vector(cfg: dict, key: str, n: int, section: str) -> np.ndarray:
    if key not in cfg:
        raise ValueError(f"robot.{section}.{key} is missing")
    value = np.asarray(cfg[key], dtype=float)
    if value.shape != (n,):
        raise ValueError(f"robot.{section}.{key} needs {n} values (one per joint), got shape {value.shape}")
    return value


class Plant:
    """Arm + motors + servo + environment; the whole state is `state` = [q, qd, i, servo].

    gains: the `servo:` section (kp, ki, kd per joint, derivative_filter_s, anti_windup);
    environment: any object with force_on_tool(t, p) -> (2,) force ON the tool (N) at tool
    position p (m). One that also has a `contact_model` (environment.Environment) is evaluated
    inside the compiled substep loop through it, so a subclass that overrides force_on_tool
    must set contact_model to None. No joint end stops are modelled.
    """

    def __init__(self, arm: PlanarArm, dynamics: ArmDynamics, motor: DcMotor, gains: dict,
                 environment, period_ns: int, substeps: int = 10, q0=None):
        n = arm.n
        if dynamics.n != n:
            raise ValueError("dynamics was built for a different arm")
        if int(period_ns) != period_ns or period_ns < 1 or int(substeps) != substeps or substeps < 1:
            raise ValueError(f"need an integer period_ns >= 1 and an integer substeps >= 1, got "
                             f"{period_ns}, {substeps}")
        missing = [k for k in SERVO_KEYS if k not in gains]
        if missing:
            raise ValueError(f"servo gains are missing {missing}")
        self.arm = arm
        self.dynamics = dynamics
        self.motor = motor
        self.environment = environment
        self.n = n
        self.period_ns = int(period_ns)
        self.xi = seconds(self.period_ns)    # the control period (s)
        self.substeps = int(substeps)
        self.h = self.xi / self.substeps
        self.step_index = 0
        self.time_offset_s = 0.0   # t at step 0: 0 but for the emulated drives' plant (emulated.arm)

        self._state = np.zeros(5 * n)
        self._q = self._state[:n]
        self._qd = self._state[n:2 * n]
        self._i = self._state[2 * n:3 * n]
        try:
            self.servo = PidServo(gains["kp"], gains["ki"], gains["kd"], gains["derivative_filter_s"],
                                  gains["anti_windup"], motor.voltage_limit_v, self.h,
                                  state=self._state[3 * n:])
        except ValueError as exc:
            raise ValueError(f"servo: {exc}") from None
        if self.servo.n != n:
            raise ValueError(f"servo gains are for {self.servo.n} joints, the arm has {n}")

        self._extra_inertia = np.full(n, motor.reflected_inertia)
        self._kt = motor.torque_per_ampere
        # DcMotor.current_step (exact over a substep) is linear in (i, V, qd): its responses to
        # unit inputs give [tau_mean; i_next] = (tau_v, i_v) V + (tau_qd, i_qd) qd + (tau_i, i_i) i.
        (iv, mv), (iq, mq), (ii, mi) = (tuple(map(float, motor.current_step(*u, self.h)))
                                        for u in ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)))
        kt = self._kt
        self._elec = (kt * mv, kt * mq, kt * mi, iv, iq, ii)
        contact = getattr(environment, "contact_model", None)
        self._use_contact = contact is not None
        self._contact = contact if contact is not None else (np.zeros(7), np.zeros(1), np.ones(1), np.zeros(1))
        self._work = np.zeros((n + 10, n))
        self._zero_rate = np.zeros(n)
        # integrate's constant arguments (the models' parameters are fixed once built).
        self._kernel_args = (self.servo.kernel_args, self._elec, dynamics.kernel_constants,
                             self._extra_inertia, self._contact)
        self.reset(np.zeros(n) if q0 is None else q0)

    @classmethod
    def from_config(cls, robot_cfg: dict, arm: PlanarArm, environment, q0,
                    period_ns: int) -> "Plant":
        """From the `robot` dict (config/robot.yaml); ValueError on a missing key or wrong shape."""
        n = arm.n
        for section in ("friction", "motor", "servo"):
            if not isinstance(robot_cfg.get(section), dict):
                raise ValueError(f"robot.{section} is missing or not a mapping")
        gravity = np.asarray(robot_cfg.get("gravity_m_s2", (0.0, -9.81)), dtype=float)
        if gravity.shape != (2,):
            raise ValueError(f"robot.gravity_m_s2 must be a 2-vector, got shape {gravity.shape}")
        fr = robot_cfg["friction"]
        dynamics = ArmDynamics(arm, gravity, _vector(fr, "viscous_Nms_rad", n, "friction"),
                               _vector(fr, "coulomb_Nm", n, "friction"),
                               float(fr.get("coulomb_velocity_rad_s", 1e-3)))
        motor = DcMotor.from_config(robot_cfg["motor"])
        sv = robot_cfg["servo"]
        gains = {k: _vector(sv, k, n, "servo") for k in ("kp", "ki", "kd")}
        for key in ("derivative_filter_s", "anti_windup"):
            if key not in sv or np.ndim(sv[key]) != 0:
                raise ValueError(f"robot.servo.{key} must be a scalar")
            gains[key] = float(sv[key])
        substeps = robot_cfg.get("physics", {}).get("substeps", 10)
        return cls(arm, dynamics, motor, gains, environment, period_ns, substeps, q0)

    # --- state --------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """[q (rad), qd (rad/s), i (A), u_I (V), x (rad)], each n long; assignment copies in."""
        return self._state

    @state.setter
    def state(self, value) -> None:
        self._state[:] = value

    @property
    def q(self) -> np.ndarray:
        return self._q

    @property
    def qd(self) -> np.ndarray:
        return self._qd

    @property
    def current(self) -> np.ndarray:
        return self._i

    @property
    def t(self) -> float:
        """time_offset_s + step_index * xi (s), not an accumulated sum. loop.run_steps
        counts from step_index alone: a plant it runs keeps time_offset_s at 0."""
        return self.time_offset_s + self.step_index * self.xi

    def warm_up(self) -> None:
        """Load (or, the first time, compile) the kernels now, by stepping a copy once: a
        process that must answer within a control period (drive_emulator) or that others
        wait on (plant_sim) does not stall for seconds at its first step on a fresh machine."""
        twin = copy.deepcopy(self)
        twin.step(twin.q, np.zeros(self.n))
        _ = twin.tool_force

    def compiled_args(self) -> tuple | None:
        """What loop.run_steps takes of the plant, None if the environment is not the compiled
        contact model: (state, voltage, h, substeps, servo, elec, dynamics, extra, contact, work,
        k_t, link lengths), integrate's arguments and the effort's k_t."""
        if not self._use_contact:
            return None
        return (self._state, self.servo.voltage, self.h, self.substeps, *self._kernel_args, self._work,
                self._kt, self.arm.lengths)

    def absorb_compiled(self, steps: int) -> None:
        """After loop.run_steps took `steps` control steps on the arrays compiled_args() handed
        out (updated in place): the step count, and so t, that as many step() calls leave."""
        self.step_index += steps

    def reset(self, q0, step_index: int = 0) -> None:
        """At rest at q0, currents and PID integrators pre-loaded to hold the static load.

        The static load is gravity plus the environment's force at q0 (tau = g - J^T f_tool);
        the current that balances it, and the voltage R i that drives that current at rest,
        are set directly, so a start at rest neither sags nor kicks.
        """
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (self.n,):
            raise ValueError(f"q0 needs {self.n} joint angles, got shape {q0.shape}")
        self.step_index = int(step_index)
        self._q[:] = q0
        self._qd[:] = 0.0
        f = self.environment.force_on_tool(self.t, self.arm.fk(q0))
        tau = self.dynamics.gravity_torque(q0) - self.arm.jacobian(q0).T @ f
        self._i[:] = tau / self._kt
        voltage = self.motor.resistance_ohm * self._i
        if np.any(np.abs(voltage) > self.motor.voltage_limit_v):
            raise ValueError(f"the motors cannot hold q0: need {voltage.tolist()} V, limit "
                             f"{self.motor.voltage_limit_v} V")
        self.servo.hold(voltage)

    # --- outputs ------------------------------------------------------------------------
    @property
    def effort(self) -> np.ndarray:
        """Joint torques from the motors, N eta k_t i (N m)."""
        return self._kt * self._i

    @property
    def motor_voltage(self) -> np.ndarray:
        """Voltage applied over the last physics substep (V)."""
        return self.servo.voltage.copy()

    @property
    def tool_position(self) -> np.ndarray:
        return self.arm.fk(self._q)

    @property
    def tool_force(self) -> np.ndarray:
        """True force ON the tool at the current state (N, base frame), a new array."""
        if self._use_contact:  # environment.Environment: its kernel, as in the substep loop
            return np.array(contact_force(*self._contact, self.t, *tip(self._q, self.arm.lengths)))
        return np.array(self.environment.force_on_tool(self.t, self.arm.fk(self._q)), dtype=float)

    # --- integration --------------------------------------------------------------------
    def step(self, q_cmd, qd_cmd=None) -> None:
        """Advance one control period with the joint command held.

        The servo reference over [t_k, t_k+1) is q_cmd (a strict hold), or q_cmd + qd_cmd
        (t - t_k) when the command velocity is given: linear interpolation, as an interpolating
        drive does (CiA 402 interpolated position mode), so the error the PID differentiates
        has no staircase and the P term no half-period lag.
        """
        q_cmd = np.asarray(q_cmd, dtype=float)
        qd_cmd = self._zero_rate if qd_cmd is None else np.asarray(qd_cmd, dtype=float)
        args = self._kernel_args
        t0, h = self.t, self.h
        if self._use_contact:
            failed = integrate(self._state, self.servo.voltage, q_cmd, qd_cmd, t0, h, 0, self.substeps,
                               *args, True, (0.0, 0.0), self._work)
        else:  # an environment of unknown form: called once per substep
            failed = 0
            for k in range(self.substeps):
                f = self.environment.force_on_tool(t0 + k * h, self.arm.fk(self._q))
                failed = integrate(self._state, self.servo.voltage, q_cmd, qd_cmd, t0, h, k, k + 1,
                                   *args, False, (float(f[0]), float(f[1])), self._work)
                if failed:
                    break
        if failed:
            raise np.linalg.LinAlgError(f"mass matrix not positive definite at substep {failed - 1}")
        self.step_index += 1
