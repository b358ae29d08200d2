"""Inverse kinematics of a redundant arm: pseudo-inverse, damped least squares, null-space motion.

Eq. 4-11 of the paper. The IK here is closed-loop and discrete (CLIK): each control period
it moves its own joint command q so that fk(q) follows the commanded position x_c,

    q_k = q_{k-1} + J#(q_{k-1}) (x_c,k - fk(q_{k-1})) + xi k (I - J+ J) z,

with J# the DLS inverse (eq. 6-7), z = grad w (eq. 11) and the normalised Yoshikawa gain k.

The first functions below are the general matrix forms, the readable reference (the tests
check the compiled step against them). IkResolver's step is one compiled kernel, `clik_step`,
on the 2 x n position Jacobian of a planar arm, where every matrix to invert is the 2 x 2
G = J J^T = [[a, b], [b, d]]: its smaller eigenvalue is sigma_min^2 (eq. 7), (G + lambda^2 I)^-1
is the explicit 2 x 2 inverse (eq. 6) and the projector of eq. 5 is applied as z - J^T G^-1 (J z),
never formed. Those closed forms replace an SVD, a solve and an inverse per control period.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from avic_control.jit import kernel
from avic_control.robot_model import PlanarArm, chain_sums, gram, manipulability_gradient_from
from avic_control.timebase import seconds


def pseudo_inverse(J: np.ndarray) -> np.ndarray:
    """Right Moore-Penrose inverse J+ = J^T (J J^T)^-1 (eq. 4); needs full row rank."""
    return J.T @ np.linalg.inv(J @ J.T)


@kernel
def variable_damping(sigma_min: float, kappa: float, lambda_max: float) -> float:
    """Chiaverini's damping lambda^2 (eq. 7).

    lambda^2 = 0 if sigma_min >= kappa, else (1 - (sigma_min/kappa)^2) lambda_max^2.
    The paper calls sigma_m the *maximum* singular value; the rule only makes sense (and
    Chiaverini et al. 1991 state it) with the smallest one, which is used here.
    """
    if sigma_min >= kappa:
        return 0.0
    return (1.0 - (sigma_min / kappa) ** 2) * lambda_max**2


def dls_inverse(J: np.ndarray, lambda_sq: float) -> np.ndarray:
    """Damped least-squares inverse J^T (J J^T + lambda^2 I)^-1 (eq. 6)."""
    m = J.shape[0]
    return J.T @ np.linalg.solve(J @ J.T + lambda_sq * np.eye(m), np.eye(m))


def null_space_projector(J: np.ndarray) -> np.ndarray:
    """I - J+ J: joint motions that leave the end effector fixed (eq. 5)."""
    return np.eye(J.shape[1]) - pseudo_inverse(J) @ J


def gradient_projection(J: np.ndarray, grad: np.ndarray, mu: float) -> np.ndarray:
    """Null-space joint rate mu (I - J+ J) grad Omega (eq. 8-10)."""
    return mu * null_space_projector(J) @ grad


@kernel
def smallest_eigenvalue_2x2(a: float, b: float, d: float) -> float:
    """Smaller eigenvalue of the symmetric [[a, b], [b, d]]: sigma_min^2 of J when G = J J^T.

    lambda_max = (a + d)/2 + sqrt(((a - d)/2)^2 + b^2) and lambda_min = det / lambda_max, which
    (unlike (a + d)/2 - sqrt(...)) keeps its relative accuracy near a singularity.
    """
    lam_max = 0.5 * (a + d) + math.hypot(0.5 * (a - d), b)
    return max((a * d - b * b) / lam_max, 0.0) if lam_max > 0.0 else 0.0


@kernel
def solve_2x2(a: float, b: float, d: float, r0: float, r1: float) -> tuple[float, float]:
    """[[a, b], [b, d]]^-1 (r0, r1) by the explicit inverse [[d, -b], [-b, a]] / (a d - b^2)."""
    det = a * d - b * b
    return (d * r0 - b * r1) / det, (a * r1 - b * r0) / det


def yoshikawa_step(J: np.ndarray, z: np.ndarray, k1: float) -> np.ndarray:
    """Null-space joint rate (I - J+ J) z k with k = k1 / (2 sqrt(z (I - J+ J) z^T)) (eq. 11).

    The normalisation makes the null-space rate's norm k1/2 rad/s whatever |z| is
    (P = I - J+J is a symmetric projector, so |P z| = sqrt(z P z^T)), 0 <= k1 <= 1.
    Returns zeros where the projected gradient vanishes (already at the null-space optimum).
    """
    if not 0.0 <= k1 <= 1.0:
        raise ValueError(f"k1 must lie in [0, 1], got {k1}")
    P = null_space_projector(J)
    Pz = P @ z
    norm = np.sqrt(max(float(z @ Pz), 0.0))
    if norm < 1e-12:
        return np.zeros_like(z)
    return Pz * (k1 / (2.0 * norm))


@kernel
def joint_rate(q_cmd, q_prev, xi: float):
    """The joint rate sent with q_cmd (JointState.velocity of /joint_command): the backward
    difference (q_cmd - q_prev) / xi over one control step of xi s (arrays); arrays of steps work too."""
    return (q_cmd - q_prev) / xi


@kernel
def clik_step(q: np.ndarray, x_c: np.ndarray, lengths: np.ndarray, limits: np.ndarray, kappa: float,
              lambda_max: float, k1: float, xi: float, out: np.ndarray) -> None:
    """One CLIK step from q towards x_c: the new joint command, written into out (n,).

        q_k = clip(q + J# (x_c - fk(q)) + xi (I - J+ J) z k,  limits)

    J# the DLS inverse J^T (G + lambda^2 I)^-1 with lambda^2 from sigma_min^2 of G (eq. 6-7);
    the null-space term (eq. 8-11, as `yoshikawa_step`: z = grad w, k = k1 / (2 |P z|), zero
    where the projected gradient vanishes) only if k1 > 0, xi the sampling period (s). (I - J+ J) z
    is z - J^T G^-1 (J z) (eq. 4-5). limits: (n, 2) [lower, upper] (rad).
    """
    C, S = chain_sums(q, lengths)
    a, b, d = gram(C, S)
    lam_sq = variable_damping(math.sqrt(smallest_eigenvalue_2x2(a, b, d)), kappa, lambda_max)
    y0, y1 = solve_2x2(a + lam_sq, b, d + lam_sq, x_c[0] - C[0], x_c[1] - S[0])
    dq = C * y1 - S * y0
    if k1 > 0.0:
        z = manipulability_gradient_from(C, S, a, b, d)
        jz0 = jz1 = 0.0
        for i in range(z.size):
            jz0 -= S[i] * z[i]
            jz1 += C[i] * z[i]
        y0, y1 = solve_2x2(a, b, d, jz0, jz1)
        pz = z - (C * y1 - S * y0)
        zpz = 0.0
        for i in range(z.size):
            zpz += z[i] * pz[i]
        norm = math.sqrt(max(zpz, 0.0))
        if norm >= 1e-12:
            dq = dq + xi * (pz * (k1 / (2.0 * norm)))
    for i in range(q.size):
        out[i] = min(max(q[i] + dq[i], limits[i, 0]), limits[i, 1])


@dataclass
class IkResolver:
    """Discrete CLIK with DLS (method 'dls') and Yoshikawa singularity avoidance ('dls-sa').

    `state` is the joint command q (rad), the resolver's only memory. kappa (m) is the size of
    the singular region on the smallest singular value, lambda_max (m) the largest damping,
    k1 the normalised null-space gain of eq. 11. Joint limits are enforced by clipping.
    period_ns is the control period (integer ns), xi = seconds(period_ns) that of eq. 8.
    """

    arm: PlanarArm
    method: str = "dls"
    kappa: float = 0.05
    lambda_max: float = 0.03
    k1: float = 0.5
    period_ns: int = field(kw_only=True)

    def __post_init__(self):
        self.xi = seconds(self.period_ns)
        if self.method not in ("dls", "dls-sa"):
            raise ValueError(f"unknown IK method {self.method!r}: use 'dls' or 'dls-sa'")
        if self.kappa <= 0 or self.lambda_max < 0:
            raise ValueError("kappa must be > 0 and lambda_max >= 0")
        if not 0.0 <= self.k1 <= 1.0:
            raise ValueError(f"k1 must lie in [0, 1], got {self.k1}")
        self.state = np.zeros(self.arm.n)

    def reset(self, q) -> None:
        self.state = np.asarray(q, dtype=float).copy()

    @property
    def q(self) -> np.ndarray:
        return self.state

    def step(self, x_c) -> np.ndarray:
        """One CLIK step towards the commanded position x_c (m); returns the new q command
        (`clik_step`, with the null-space term for 'dls-sa')."""
        if not 0.0 <= self.k1 <= 1.0:
            raise ValueError(f"k1 must lie in [0, 1], got {self.k1}")
        k1 = self.k1 if self.method == "dls-sa" else 0.0
        q = np.empty(self.arm.n)          # a new array: a caller may keep the last command
        clik_step(self.state, np.array(x_c, dtype=float), self.arm.lengths, self.arm.joint_limits,
                  self.kappa, self.lambda_max, k1, self.xi, q)
        self.state = q
        return q

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of the resolver: (q, lengths, joint limits, kappa, lambda_max,
        k1), clik_step's arguments as step() passes them (k1 = 0 for 'dls'; xi, the control
        period every piece shares, comes in the impedance law's). q is a
        copy of the state for the run to write in place: step() replaces the state and never
        writes into it, so a caller may hold an earlier command."""
        return (self.state.copy(), self.arm.lengths, self.arm.joint_limits, self.kappa, self.lambda_max,
                self.k1 if self.method == "dls-sa" else 0.0)

    def absorb_compiled(self, q) -> None:
        """After loop.run_steps: its last joint command q becomes the state (copied, as reset)."""
        self.reset(q)

    def solve(self, x, q_seed, iterations: int = 200, tol: float = 1e-10) -> np.ndarray:
        """Static IK: iterate DLS (no null-space motion) from q_seed to fk(q) = x."""
        q = np.array(q_seed, dtype=float)   # own, writable copies: clik_step's one specialisation
        x = np.array(x, dtype=float)
        for _ in range(iterations):
            if math.hypot(*(x - self.arm.fk(q))) < tol:
                return q
            q_next = np.empty_like(q)
            clik_step(q, x, self.arm.lengths, self.arm.joint_limits, self.kappa, self.lambda_max, 0.0, 0.0, q_next)
            q = q_next
        raise ValueError(f"IK did not converge to {x.tolist()} from {list(q_seed)}")
