"""Outer force loops: classical position-based impedance (PBIC) and adaptive variable impedance (AVIC).

Both work per task axis (x, y) with diagonal M, B, K, on the force the tool exerts,
f_e = -f_tool, and the desired force f_d (docs/conventions.md). Both are discretised with
semi-implicit Euler at the sampling period xi = seconds(period_ns) (velocity first, then position), which is
the update the batch simulator, the ROS node and the stability analysis all use.

Sign convention: eq. 37's f_e = k_e (x - x_e) along the inward normal, so the consistent
error is eq. 29's e = x_e' - x_c (x_c = x_e' - e). The paper's eq. 18-19 use the opposite
pair; combined with eq. 37 as printed, the loop would push away from the surface.

Each step is one compiled kernel (avic_control.jit), `pbic_step` and `avic_step`, written one
axis after the other as the equations below; the classes hold the validated gains and the state
and are what the batch simulator, the ROS node and the stability analysis call. The gains
M, B, K (K_free), gamma are (2,) arrays, one entry per task axis.

Both classes hand the batch step (loop.run_steps) one tuple layout, `compiled_args()`, with a
slot of its own for every gain of either law:

    (adaptive, state, M, B, K, k_e_nominal, K_free, gamma, delta_x_e, contact_threshold,
     xi, start, velocity, normal)

pbic_step reads K and k_e_nominal, avic_step K_free, gamma, delta_x_e and contact_threshold;
both read M, B, the sampling period xi = seconds(period_ns) and the task's path (start,
velocity, normal). The slots of the other
law hold NOT_A_GAIN (a scalar, or both axes of an array), which that law's kernel never reads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from avic_control.jit import kernel
from avic_control.timebase import seconds
from avic_control.trajectory import SurfaceTask, surface_point_at

NOT_A_GAIN = math.nan
"""What compiled_args() puts in the other law's slots: NaN, so a kernel that read one would
give NaN, not a plausible number."""


def _axes(value, name: str, positive: bool = False, nonneg: bool = False) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (2,)).copy()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be > 0 on both axes, got {arr.tolist()}")
    if nonneg and np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0 on both axes, got {arr.tolist()}")
    return arr


@kernel
def pbic_step(state: np.ndarray, f_e0: float, f_e1: float, f_d0: float, f_d1: float, start: np.ndarray,
              velocity: np.ndarray, normal: np.ndarray, t: float, k_e_nominal: float, M: np.ndarray,
              B: np.ndarray, K: np.ndarray, xi: float, x_c: np.ndarray, force_error: np.ndarray) -> None:
    """ClassicalImpedance's step (eq. 20-21) at t: state [E, E'] updated in place, x_c and
    force_error = f_e - f_d written; xi the sampling period (s).

    Per axis: E''_k = (df_k - B E'_{k-1} - K E_{k-1}) / M, E'_k = E'_{k-1} + xi E''_k,
    E_k = E_{k-1} + xi E'_k, x_c = x_r - E; df = f_e - f_d, x_r = x_e(t) + f_d / k_e_nominal
    (eq. 26) on the task's path (start, velocity, normal).
    """
    x_e0, x_e1 = surface_point_at(start, velocity, normal, t, 0.0)
    x_r0, x_r1 = x_e0 + f_d0 / k_e_nominal, x_e1 + f_d1 / k_e_nominal
    E0, E1, Ed0, Ed1 = state[0], state[1], state[2], state[3]
    df0, df1 = f_e0 - f_d0, f_e1 - f_d1
    Ed0 = Ed0 + xi * ((df0 - B[0] * Ed0 - K[0] * E0) / M[0])
    Ed1 = Ed1 + xi * ((df1 - B[1] * Ed1 - K[1] * E1) / M[1])
    E0, E1 = E0 + xi * Ed0, E1 + xi * Ed1
    state[0], state[1], state[2], state[3] = E0, E1, Ed0, Ed1
    x_c[0], x_c[1] = x_r0 - E0, x_r1 - E1
    force_error[0], force_error[1] = df0, df1


@kernel
def avic_step(state: np.ndarray, f_e0: float, f_e1: float, f_d0: float, f_d1: float, start: np.ndarray,
              velocity: np.ndarray, normal: np.ndarray, t: float, delta_x_e: float, M: np.ndarray, B: np.ndarray,
              K_free: np.ndarray, gamma: np.ndarray, contact_threshold: float, xi: float, x_c: np.ndarray,
              force_error: np.ndarray) -> bool:
    """AdaptiveImpedance's step (eq. 32-35) at t: state updated in place, x_c and force_error =
    f_e - f_d written; returns whether in contact. xi is the sampling period (s, eq. 34-35).

    state = [e (2), e' (2), psi (2), (f_d - f_e)_{k-1} (2)], df = f_e - f_d, x_e' = x_e(t) +
    delta_x_e n the estimated surface point (eq. 31) on the task's path (start, velocity, normal).
    Per axis, in contact (|f_e| >= contact_threshold):
        psi_k = psi_{k-1} + gamma (f_d - f_e)_{k-1} / b,  e''_k = (df_k - b (e'_{k-1} + psi_k)) / m
    in free space (psi held): e''_k = (df_k - b e'_{k-1} - K_free e_{k-1}) / m; then
    e'_k = e'_{k-1} + xi e''_k, e_k = e_{k-1} + xi e'_k, x_c = x_e' - e.
    """
    x_e0, x_e1 = surface_point_at(start, velocity, normal, t, delta_x_e)
    e0, e1, ed0, ed1 = state[0], state[1], state[2], state[3]
    psi0, psi1, prev0, prev1 = state[4], state[5], state[6], state[7]
    df0, df1 = f_e0 - f_d0, f_e1 - f_d1
    m0, m1, b0, b1 = M[0], M[1], B[0], B[1]
    in_contact = math.hypot(f_e0, f_e1) >= contact_threshold
    if in_contact:
        psi0, psi1 = psi0 + gamma[0] * prev0 / b0, psi1 + gamma[1] * prev1 / b1          # eq. 35
        edd0, edd1 = (df0 - b0 * (ed0 + psi0)) / m0, (df1 - b1 * (ed1 + psi1)) / m1      # eq. 34
    else:
        edd0, edd1 = (df0 - b0 * ed0 - K_free[0] * e0) / m0, (df1 - b1 * ed1 - K_free[1] * e1) / m1
    ed0, ed1 = ed0 + xi * edd0, ed1 + xi * edd1
    e0, e1 = e0 + xi * ed0, e1 + xi * ed1
    state[0], state[1], state[2], state[3] = e0, e1, ed0, ed1
    state[4], state[5], state[6], state[7] = psi0, psi1, f_d0 - f_e0, f_d1 - f_e1
    x_c[0], x_c[1] = x_e0 - e0, x_e1 - e1
    force_error[0], force_error[1] = df0, df1
    return in_contact


@dataclass
class ClassicalImpedance:
    """PBIC (eq. 16-22) with the reference of eq. 26 built from a nominal stiffness.

    x_r = x_e + f_d / k_e_nominal; M E'' + B E' + K E = f_e - f_d (eq. 20); x_c = x_r - E
    (eq. 21 in this sign convention). Discrete update at step k:
        E''_k = (df_k - B E'_{k-1} - K E_{k-1}) / M,  E'_k = E'_{k-1} + xi E''_k,
        E_k = E_{k-1} + xi E'_k.
    With k_e != k_e_nominal the steady-state force error is eq. 25's
    K/(K + k_e) [k_e (x_r - x_e) - f_d].  `state` = [E (2), E' (2)]. period_ns is the control
    period (integer ns), xi = seconds(period_ns).
    """

    task: SurfaceTask
    M: np.ndarray
    B: np.ndarray
    K: np.ndarray
    k_e_nominal: float
    period_ns: int = field(kw_only=True)

    def __post_init__(self):
        self.xi = seconds(self.period_ns)
        self.M = _axes(self.M, "M", positive=True)
        self.B = _axes(self.B, "B", positive=True)
        self.K = _axes(self.K, "K", nonneg=True)
        if not self.k_e_nominal > 0:
            raise ValueError(f"k_e_nominal must be > 0, got {self.k_e_nominal}")
        self.state = np.zeros(4)
        self.force_error = np.zeros(2)

    def reference(self, t: float, f_d) -> np.ndarray:
        """x_r of eq. 26: the surface point pushed in by f_d / k_e_nominal."""
        return self.task.surface_point(t) + np.asarray(f_d) / self.k_e_nominal

    def step(self, t: float, f_e, f_d) -> np.ndarray:
        """x_c for the force f_e the tool exerts and the desired f_d (N, (2,) each) at t (`pbic_step`)."""
        x_c, self.force_error = np.empty(2), np.empty(2)
        pbic_step(self.state, float(f_e[0]), float(f_e[1]), float(f_d[0]), float(f_d[1]), *self.task.path,
                  float(t), float(self.k_e_nominal), self.M, self.B, self.K, self.xi, x_c, self.force_error)
        return x_c

    def rebase(self, t: float, x_c, f_d) -> None:
        """Make the next output continue from x_c (bumpless): E = x_r(t) - x_c, E' kept."""
        self.state[:2] = self.reference(t, f_d) - np.asarray(x_c)

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of PBIC, in the module docstring's layout: pbic_step's
        arguments, the state by reference (the run updates it in place), NOT_A_GAIN in AVIC's
        K_free, gamma, delta_x_e and contact_threshold."""
        return (False, self.state, self.M, self.B, self.K, float(self.k_e_nominal), np.full(2, NOT_A_GAIN),
                np.full(2, NOT_A_GAIN), NOT_A_GAIN, NOT_A_GAIN, self.xi, *self.task.path)

    def absorb_compiled(self, force_error: np.ndarray, in_contact: bool) -> None:
        """After loop.run_steps: its last step's f_e - f_d (taken, not copied). in_contact is
        AVIC's; PBIC keeps no contact state (ForceLoop tells it from |f| >= 1 N)."""
        self.force_error = force_error

    def set_gains(self, t: float, f_d, M=None, B=None, K=None, k_e_nominal=None, f_d_new=None):
        """Change gains or f_d without a jump in x_c: E absorbs any jump of x_r (bumpless)."""
        x_c = self.reference(t, f_d) - self.state[:2]
        self.M = _axes(self.M if M is None else M, "M", positive=True)
        self.B = _axes(self.B if B is None else B, "B", positive=True)
        self.K = _axes(self.K if K is None else K, "K", nonneg=True)
        if k_e_nominal is not None:
            if not k_e_nominal > 0:
                raise ValueError(f"k_e_nominal must be > 0, got {k_e_nominal}")
            self.k_e_nominal = float(k_e_nominal)
        self.rebase(t, x_c, f_d if f_d_new is None else f_d_new)


@dataclass
class AdaptiveImpedance:
    """AVIC (eq. 34-35): m e'' + b (e' + psi) = f_e - f_d in contact, psi adapted online.

    x_e' = x_e + delta_x_e n over-estimates the environment position (into the material,
    delta_x_e > 0, sec. 3.2) and x_c = x_e' - e. Discrete update at step k (xi = seconds(period_ns),
    the sampling period; period_ns the control period in integer ns):
      contact (|f_e| >= contact_threshold, K = 0):
        psi_k = psi_{k-1} + gamma (f_d - f_e)_{k-1} / b            (eq. 35)
        e''_k = (df_k - b (e'_{k-1} + psi_k)) / m                  (eq. 34)
      free space (|f_e| < contact_threshold, eq. 32 with K = K_free, psi held):
        e''_k = (df_k - b e'_{k-1} - K_free e_{k-1}) / m
      then e'_k = e'_{k-1} + xi e''_k, e_k = e_{k-1} + xi e'_k.
    `state` = [e (2), e' (2), psi (2), (f_d - f_e)_{k-1} (2)].
    """

    task: SurfaceTask
    M: np.ndarray
    B: np.ndarray
    K_free: np.ndarray
    gamma: np.ndarray
    delta_x_e: float
    contact_threshold: float = 1.0
    period_ns: int = field(kw_only=True)

    def __post_init__(self):
        self.xi = seconds(self.period_ns)
        self.M = _axes(self.M, "M", positive=True)
        self.B = _axes(self.B, "B", positive=True)
        self.K_free = _axes(self.K_free, "K_free", nonneg=True)
        self.gamma = _axes(self.gamma, "gamma", nonneg=True)
        if not self.delta_x_e > 0:
            raise ValueError(f"delta_x_e must be > 0 (over-estimate, sec. 3.2), got {self.delta_x_e}")
        self.state = np.zeros(8)
        self.state[:2] = self.delta_x_e * self.task.normal  # x_c(0) = x_e(0): start at the surface
        self.in_contact = False
        self.force_error = np.zeros(2)

    @property
    def psi(self) -> np.ndarray:
        return self.state[4:6]

    def estimated_surface(self, t: float) -> np.ndarray:
        return self.task.surface_point(t) + self.delta_x_e * self.task.normal

    def step(self, t: float, f_e, f_d) -> np.ndarray:
        """x_c for the force f_e the tool exerts and the desired f_d (N, (2,) each) at t (`avic_step`)."""
        x_c, self.force_error = np.empty(2), np.empty(2)
        self.in_contact = avic_step(self.state, float(f_e[0]), float(f_e[1]), float(f_d[0]), float(f_d[1]),
                                    *self.task.path, float(t), float(self.delta_x_e), self.M, self.B, self.K_free,
                                    self.gamma, float(self.contact_threshold), self.xi, x_c, self.force_error)
        return x_c

    def rebase(self, t: float, x_c, f_d=None) -> None:
        """Make the next output continue from x_c (bumpless): e = x_e'(t) - x_c; e', psi kept."""
        self.state[:2] = self.estimated_surface(t) - np.asarray(x_c)

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of AVIC, in the module docstring's layout: avic_step's
        arguments, the state by reference (the run updates it in place), NOT_A_GAIN in PBIC's K
        and k_e_nominal."""
        return (True, self.state, self.M, self.B, np.full(2, NOT_A_GAIN), NOT_A_GAIN, self.K_free, self.gamma,
                float(self.delta_x_e), float(self.contact_threshold), self.xi, *self.task.path)

    def absorb_compiled(self, force_error: np.ndarray, in_contact: bool) -> None:
        """After loop.run_steps: its last step's f_e - f_d (taken, not copied) and whether that
        step was in contact (|f_e| >= contact_threshold)."""
        self.force_error = force_error
        self.in_contact = bool(in_contact)

    def set_gains(self, M=None, B=None, K_free=None, gamma=None):
        """Change gains without a jump: b psi (the adapted force) is kept when B changes."""
        if B is not None:
            B = _axes(B, "B", positive=True)
            self.state[4:6] *= self.B / B
            self.B = B
        self.M = _axes(self.M if M is None else M, "M", positive=True)
        self.K_free = _axes(self.K_free if K_free is None else K_free, "K_free", nonneg=True)
        self.gamma = _axes(self.gamma if gamma is None else gamma, "gamma", nonneg=True)
