"""Joint position servo: parallel-form PID per joint whose output is the motor voltage (sec. 4).

    u = Kp e + Ki int e dt + Kd D e,    D = s / (tau_d s + 1),    V = clip(u, -V_max, V_max)

with e = q_ref - q. The derivative acts on the error through a first-order filter (tau_d):
D e is the rate of change of x, the error low-passed with time constant tau_d, over one step,
with the low-pass discretised exactly: x += alpha (e - x), alpha = 1 - exp(-dt/tau_d), and
D e = alpha (e - x) / dt (exact on a ramp in steady state; -> (e - x)/tau_d as dt -> 0).
Anti-windup is by back-calculation: the integral term
u_I = Ki int e (kept in volts) evolves as du_I/dt = Ki e + k_aw (V - u), so under saturation it
settles instead of growing, and leaves it smoothly (no switching as with clamping). The servo
runs at the physics substep rate dt; `pid_update` is the compiled update that both
PidServo.update and the plant's substep loop run.
"""
from __future__ import annotations

import math

import numpy as np

from avic_control.jit import kernel


@kernel
def pid_update(u_i, x, q_ref, q, gains, ki_dt, kaw_dt, alpha, voltage_limit, voltage):
    """One period of the servo on every joint; u_i, x are updated and voltage written in place.

    gains = (step_gain, kd_tau) rows, step_gain = Kp + Kd alpha/dt, kd_tau = Kd alpha/dt; ki_dt =
    Ki dt per joint, kaw_dt = k_aw dt (see PidServo.update for the equations).
    """
    for j in range(q.size):
        e = q_ref[j] - q[j]
        u = u_i[j] - gains[1, j] * x[j] + gains[0, j] * e
        v = max(min(u, voltage_limit), -voltage_limit)
        voltage[j] = v
        u_i[j] = ki_dt[j] * e + kaw_dt * (v - u) + u_i[j]
        x[j] = alpha * e + (1.0 - alpha) * x[j]


class PidServo:
    """Per-joint PID to motor voltage; `state` = [u_I (n, V), x (n, rad)] is one numpy vector.

    kp (V/rad), ki (V/(rad s)), kd (V s/rad): per-joint gains; derivative_filter_s: tau_d (s);
    anti_windup: back-calculation gain k_aw (1/s); voltage_limit: V_max (V); dt: update
    period (s). `state` may be a view into a larger vector (the plant's); it is updated in place.
    """

    def __init__(self, kp, ki, kd, derivative_filter_s: float, anti_windup: float,
                 voltage_limit: float, dt: float, state: np.ndarray | None = None):
        self.kp = np.asarray(kp, dtype=float)
        n = self.kp.size
        self.ki = np.asarray(ki, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        for name, g in (("kp", self.kp), ("ki", self.ki), ("kd", self.kd)):
            if g.shape != (n,):
                raise ValueError(f"servo {name} needs {n} values (one per joint), got shape {g.shape}")
            if np.any(g < 0) or not np.all(np.isfinite(g)):
                raise ValueError(f"servo {name} must be finite and >= 0, got {g.tolist()}")
        if not (derivative_filter_s > 0 and anti_windup >= 0 and voltage_limit > 0 and dt > 0):
            raise ValueError("need derivative_filter_s > 0, anti_windup >= 0, voltage_limit > 0, dt > 0")
        if anti_windup * dt >= 1:
            raise ValueError(f"anti_windup * dt = {anti_windup * dt:.3g} must be < 1 for the "
                             "discrete back-calculation to settle without oscillating")
        self.n = n
        self.derivative_filter_s = float(derivative_filter_s)
        self.anti_windup = float(anti_windup)
        self.voltage_limit = float(voltage_limit)
        self.dt = float(dt)
        if state is None:
            state = np.zeros(2 * n)
        if state.shape != (2 * n,):
            raise ValueError(f"servo state must have shape ({2 * n},), got {state.shape}")
        self._state = state
        self._u_i = state[:n]
        self._x = state[n:]
        # The update (see update): alpha of the derivative filter, Kd alpha/dt.
        alpha = -math.expm1(-self.dt / self.derivative_filter_s)
        kd_tau = self.kd * alpha / self.dt
        self.step_gain = self.kp + kd_tau  # V/rad on the first update after a step (the kick)
        # The arguments of pid_update after (u_i, x, q_ref, q).
        self.kernel_args = (np.vstack([self.step_gain, kd_tau]), self.ki * self.dt,
                            self.anti_windup * self.dt, alpha, self.voltage_limit)
        self.voltage = np.zeros(n)

    @property
    def state(self) -> np.ndarray:
        return self._state

    @state.setter
    def state(self, value) -> None:
        self._state[:] = value

    def hold(self, voltage) -> None:
        """Zero error, integral term pre-loaded with `voltage` (V): the output stays `voltage`."""
        self._u_i[:] = voltage
        self._x[:] = 0.0
        self.voltage[:] = np.clip(voltage, -self.voltage_limit, self.voltage_limit)

    def update(self, q_ref, q) -> np.ndarray:
        """One period dt: return the saturated voltage V (V), an internal buffer.

        u = (Kp + Kd alpha/dt) e + u_I - Kd alpha/dt x = step_gain e + u_I - kd_tau x,
        V = clip(u), then u_I += dt (Ki e + k_aw (V - u)) and x += alpha (e - x).
        """
        pid_update(self._u_i, self._x, np.asarray(q_ref, dtype=float), np.asarray(q, dtype=float),
                   *self.kernel_args, self.voltage)
        return self.voltage
