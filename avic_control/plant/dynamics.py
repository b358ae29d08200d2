"""Rigid-body dynamics of the planar nR arm by Euler-Lagrange (paper sec. 2.3, eq. 12-13).

    H(q) qdd + C(q, qd) qd + g(q) + f(qd) = tau + J^T f_tool                        (eq. 13)

f_tool is the force the environment applies ON the tool (docs/conventions.md), so the
paper's -J^T F_ext is +J^T f_tool with F_ext = -f_tool.

Absolute link angles phi = T q (T lower-triangular ones) make every term a short vectorised
formula. Link i's centre of mass is p_i = sum_l r_il u(phi_l), u = (cos, sin), with lever
r_il = L_l for l < i, L_c,i for l = i and 0 for l > i, hence J_c,i = U' diag(r_i) T and

    H = sum_i m_i J_c,i^T J_c,i + I_i a_i a_i^T = T^T (A o cos(phi_l - phi_m) + diag(I)) T,

with A = sum_i m_i r_i r_i^T a constant matrix, a_i the angular Jacobian of link i (ones up to
i: its angular velocity is qd_1 + ... + qd_i) and o the elementwise product.

The same change of coordinates gives every other term: with u = (cos, sin) phi and T^T the
sum from link a to the tip,

    J^T f_tool - g = T^T (L o (c f_y - s f_x) + b_gy o c - b_gx o s),
    C qd = T^T (A o sin(phi_l - phi_m)) phid^2,  phid = T qd,

b_g = gravity * sum_i m_i r_il. `accelerations` evaluates eq. 13 this way, compiled (see
avic_control.jit.py), with the link angles' cos/sin computed once and shared with the tool position
the contact needs; the numpy methods below are the reference forms the tests check it against.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from avic_control.jit import kernel
from avic_control.robot_model import PlanarArm


class DynamicsConstants(NamedTuple):
    """The constant arrays of eq. 13 in absolute angles (module docstring), for the kernels.

    The kernels take it as a plain tuple (`tuple(constants)`, same order): numba types a plain
    tuple several times faster than a named one at every call from Python.
    """

    A: np.ndarray        # (n, n) sum_i m_i r_i r_i^T (kg m^2)
    H_rot: np.ndarray    # (n, n) T^T diag(I) T, the links' rotational inertia (kg m^2)
    lengths: np.ndarray  # (n,) L_l (m)
    bgx: np.ndarray      # (n,) g_x sum_i m_i r_il (N m)
    bgy: np.ndarray      # (n,) g_y sum_i m_i r_il (N m)
    viscous: np.ndarray  # (n,) N m s/rad
    coulomb: np.ndarray  # (n,) N m
    inv_vc: float        # 1 / coulomb_velocity (s/rad)


@kernel
def link_angles(q, phi, c, s):
    """phi = T q (phi_l = q_1 + ... + q_l), c = cos phi, s = sin phi, written in place."""
    acc = 0.0
    for l in range(q.size):
        acc += q[l]
        phi[l] = acc
        c[l] = math.cos(acc)
        s[l] = math.sin(acc)


@kernel
def accelerations(phi, c, s, qd, tau, fx, fy, extra, k, H, work, qdd):
    """qdd of eq. 13, H qdd = tau + J^T f_tool - C qd - g - f(qd), written into qdd.

    phi, c, s: from link_angles; (fx, fy) = f_tool (N); extra: added to H's diagonal; k:
    DynamicsConstants as a tuple; H (n, n) and work (4, n): buffers. Returns False if the
    Cholesky factorisation of H fails (H not positive definite), True otherwise.
    """
    A, H_rot, lengths, bgx, bgy, viscous, coulomb, inv_vc = k
    n = qd.size
    phid2, v, rhs, cor = work[0], work[1], work[2], work[3]
    acc = 0.0
    for m in range(n):
        acc += qd[m]
        phid2[m] = acc * acc
        cor[m] = 0.0
    # H_phi = A o cos(phi_l - phi_m) into H, and the Coriolis forces sum_m A_lm sin(phi_l -
    # phi_m) phid_m^2, per pair l > m (cos is even, sin odd) by the angle-difference identities
    # from the links' c, s: no further cos/sin (they are most of a substep's cost).
    for l in range(n):
        H[l, l] = A[l, l]
        for m in range(l):
            cd = c[l] * c[m] + s[l] * s[m]
            sd = s[l] * c[m] - c[l] * s[m]
            H[l, m] = A[l, m] * cd
            H[m, l] = A[m, l] * cd
            cor[l] += A[l, m] * sd * phid2[m]
            cor[m] -= A[m, l] * sd * phid2[l]
    for l in range(n):
        v[l] = lengths[l] * (c[l] * fy - s[l] * fx) + bgy[l] * c[l] - bgx[l] * s[l] - cor[l]
    # T^T v (sums towards the tip) plus the joint-side terms.
    acc = 0.0
    for a in range(n - 1, -1, -1):
        acc += v[a]
        rhs[a] = tau[a] + acc - viscous[a] * qd[a] - coulomb[a] * math.tanh(qd[a] * inv_vc)
    # H = T^T H_phi T + H_rot + diag(extra): sums towards the tip along rows, then columns.
    for l in range(n):
        for b in range(n - 2, -1, -1):
            H[l, b] += H[l, b + 1]
    for a in range(n - 2, -1, -1):
        for b in range(n):
            H[a, b] += H[a + 1, b]
    for a in range(n):
        for b in range(n):
            H[a, b] += H_rot[a, b]
        H[a, a] += extra[a]
    # Cholesky H = R R^T (R lower, in place), then R y = rhs and R^T qdd = y.
    for j in range(n):
        d = H[j, j]
        for i in range(j):
            d -= H[j, i] * H[j, i]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        H[j, j] = d
        for i in range(j + 1, n):
            t = H[i, j]
            for m in range(j):
                t -= H[i, m] * H[j, m]
            H[i, j] = t / d
    for i in range(n):
        t = rhs[i]
        for m in range(i):
            t -= H[i, m] * qdd[m]
        qdd[i] = t / H[i, i]
    for i in range(n - 1, -1, -1):
        t = qdd[i]
        for m in range(i + 1, n):
            t -= H[m, i] * qdd[m]
        qdd[i] = t / H[i, i]
    return True


def _per_joint(value, n: int, name: str) -> np.ndarray:
    out = np.zeros(n) if value is None else np.asarray(value, dtype=float)
    if out.shape != (n,):
        raise ValueError(f"{name} needs {n} values (one per joint), got shape {out.shape}")
    return out


class ArmDynamics:
    """Joint-space model of eq. 13 for a PlanarArm, with viscous + smooth Coulomb friction.

    gravity: in-plane gravity vector (m/s^2); viscous (N m s/rad) and coulomb (N m): joint-side
    friction per joint; coulomb_velocity (rad/s): width of the smooth Coulomb step.
    """

    def __init__(self, arm: PlanarArm, gravity=(0.0, -9.81), viscous=None, coulomb=None,
                 coulomb_velocity: float = 1e-3):
        n = arm.n
        self.arm = arm
        self.n = n
        self.gravity = np.asarray(gravity, dtype=float)
        if self.gravity.shape != (2,):
            raise ValueError(f"gravity must be a 2-vector (m/s^2), got shape {self.gravity.shape}")
        self.viscous = _per_joint(viscous, n, "viscous friction")
        self.coulomb = _per_joint(coulomb, n, "Coulomb friction")
        if np.any(self.viscous < 0) or np.any(self.coulomb < 0):
            raise ValueError("friction coefficients must be >= 0")
        if not coulomb_velocity > 0:
            raise ValueError(f"coulomb_velocity must be > 0 rad/s, got {coulomb_velocity}")
        self.coulomb_velocity = float(coulomb_velocity)

        self._T = np.tril(np.ones((n, n)))
        self._TT = np.ascontiguousarray(self._T.T)
        lever = np.tril(np.tile(arm.lengths, (n, 1)), -1)
        lever[np.arange(n), np.arange(n)] = arm.com
        self._A = lever.T @ (arm.masses[:, None] * lever)
        mass_lever = arm.masses @ lever  # sum_i m_i r_il: link l's first moment of mass
        self._bgx = mass_lever * self.gravity[0]
        self._bgy = mass_lever * self.gravity[1]
        self._H_rot = self._TT @ np.diag(arm.inertia) @ self._T
        self._diag = np.arange(n) * (n + 1)  # flat indices of a matrix diagonal
        self._init_forward_dynamics()

    def _init_forward_dynamics(self) -> None:
        """The constants of `accelerations` (the compiled eq. 13) and forward_dynamics' buffers."""
        n = self.n
        self.constants = DynamicsConstants(
            A=self._A, H_rot=self._H_rot, lengths=np.array(self.arm.lengths, dtype=float),
            bgx=self._bgx, bgy=self._bgy, viscous=self.viscous, coulomb=self.coulomb,
            inv_vc=1.0 / self.coulomb_velocity)
        self.kernel_constants = tuple(self.constants)
        self._zeros = np.zeros(n)
        self._work = np.zeros((n + 7, n))

    # --- eq. 13 terms -------------------------------------------------------------------
    def mass_matrix(self, q, extra_inertia=None) -> np.ndarray:
        """H(q) (kg m^2), symmetric positive definite; extra_inertia (n,) adds to the diagonal."""
        phi = self._T @ np.asarray(q, dtype=float)
        H = self._TT @ (self._A * np.cos(phi[:, None] - phi[None, :])) @ self._T + self._H_rot
        if extra_inertia is not None:
            H.flat[self._diag] += extra_inertia
        return H

    def mass_matrix_derivatives(self, q) -> np.ndarray:
        """(n, n, n) array D with D[k] = dH/dq_k, analytic.

        d cos(phi_l - phi_m)/dq_k = -sin(phi_l - phi_m) (T_lk - T_mk); the rotational and
        reflected-inertia parts are constant.
        """
        phi = self._T @ np.asarray(q, dtype=float)
        AS = self._A * np.sin(phi[:, None] - phi[None, :])
        dM = -AS[:, :, None] * (self._T[:, None, :] - self._T[None, :, :])  # [l, m, k]
        return np.einsum("la,lmk,mb->kab", self._T, dM, self._T)

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """C(q, qd) from the Christoffel symbols of H (eq. 12), so Hdot - 2C is skew-symmetric.

        C_ij = sum_k 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i) qd_k.
        """
        D = self.mass_matrix_derivatives(q)
        qd = np.asarray(qd, dtype=float)
        return 0.5 * (np.einsum("kij,k->ij", D, qd) + np.einsum("jik,k->ij", D, qd)
                      - np.einsum("ijk,k->ij", D, qd))

    def coriolis_torque(self, q, qd) -> np.ndarray:
        """C(q, qd) qd (N m) in closed form: T^T (A o sin(phi_l - phi_m)) phid^2, phid = T qd.

        In absolute angles the Christoffel matrix is C_phi,lm = A_lm sin(phi_l - phi_m) phid_m;
        the linear change of coordinates phi = T q gives C = T^T C_phi T.
        """
        phi = self._T @ np.asarray(q, dtype=float)
        phid = self._T @ np.asarray(qd, dtype=float)
        return self._TT @ ((self._A * np.sin(phi[:, None] - phi[None, :])) @ (phid * phid))

    def gravity_torque(self, q) -> np.ndarray:
        """g(q) = dV/dq (N m), V = -sum_i m_i gravity . p_i."""
        phi = self._T @ np.asarray(q, dtype=float)
        return self._TT @ (self._bgx * np.sin(phi) - self._bgy * np.cos(phi))

    def friction_torque(self, qd) -> np.ndarray:
        """f(qd) = viscous qd + coulomb tanh(qd / coulomb_velocity) (N m).

        A smooth Coulomb term instead of sign(qd): the plant integrates with a fixed step, where
        a discontinuous sign chatters around qd = 0, and controllers/analyses linearise the
        model. Keep coulomb / coulomb_velocity * step / inertia well below 2 for the explicit
        integrator to stay stable (about 0.2 with the default robot).
        """
        qd = np.asarray(qd, dtype=float)
        return self.viscous * qd + self.coulomb * np.tanh(qd / self.coulomb_velocity)

    def forward_dynamics(self, q, qd, tau, f_tool, extra_inertia=None) -> np.ndarray:
        """qdd (rad/s^2) solving eq. 13: H qdd = tau + J^T f_tool - C qd - g - f.

        f_tool (2,): force ON the tool (N, base frame); extra_inertia (n,): added to H's
        diagonal (the motors' reflected rotor inertia, kg m^2). H is SPD: Cholesky solve.
        The compiled `accelerations`, which the plant's substep loop calls directly.
        """
        qd = np.asarray(qd, dtype=float)
        extra = self._zeros if extra_inertia is None else np.asarray(extra_inertia, dtype=float)
        work = self._work
        link_angles(np.asarray(q, dtype=float), work[0], work[1], work[2])
        qdd = np.empty(self.n)
        if not accelerations(work[0], work[1], work[2], qd, np.asarray(tau, dtype=float),
                             float(f_tool[0]), float(f_tool[1]), extra, self.kernel_constants,
                             work[7:], work[3:7], qdd):
            raise np.linalg.LinAlgError("mass matrix not positive definite")
        return qdd

    # --- energy -------------------------------------------------------------------------
    def kinetic_energy(self, q, qd, extra_inertia=None) -> float:
        """K = 1/2 qd^T H qd (J)."""
        qd = np.asarray(qd, dtype=float)
        return float(0.5 * qd @ self.mass_matrix(q, extra_inertia) @ qd)

    def potential_energy(self, q) -> float:
        """V = -sum_i m_i gravity . p_i (J), zero with every centre of mass at the base."""
        phi = self._T @ np.asarray(q, dtype=float)
        return float(-(self._bgx @ np.cos(phi) + self._bgy @ np.sin(phi)))
