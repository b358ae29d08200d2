"""Planar nR serial arm: forward kinematics, Jacobian, Yoshikawa manipulability (paper sec. 2.1-2.2).

Conventions (REP-103): SI units, joint angles in rad, the arm moves in the x-y plane of
`base_link`; joint i's angle is relative to link i-1, so link i points along
phi_i = q_1 + ... + q_i. The task is the end-effector position (x, y), so a 3R arm has one
redundant degree of freedom.

Every position-level quantity comes from the chain sums of `chain_sums` (one cos and one sin
per link; compiled, avic_control.jit, as are `gram` and the manipulability gradient, so the IK's
step is compiled code end to end):

    C_i = sum_{j>=i} L_j cos phi_j,  S_i = sum_{j>=i} L_j sin phi_j,
    x = (C_1, S_1) (eq. 1),  J[:, i] = (-S_i, C_i) (eq. 2),  dJ[:, i]/dq_k = -(C, S)_{max(i,k)}.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
import numpy as np

from avic_control.jit import kernel


def tool_angle(q) -> float:
    """Orientation of the last link (and the wrist F/T sensor frame) in the plane, rad: the sum
    of the joint angles, in joint order (the batch and every node take this one): angle_sum."""
    return angle_sum(np.asarray(q, dtype=float))


@kernel
def angle_sum(q: np.ndarray) -> float:
    """q_1 + ... + q_n, summed in joint order from 0: tool_angle."""
    acc = 0.0
    for v in q:
        acc += v
    return acc


@kernel
def chain_sums(q: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, S): C_i = sum_{j>=i} L_j cos phi_j, S_i = sum_{j>=i} L_j sin phi_j (m), phi = cumsum(q).

    fk is (C[0], S[0]) and column i of J is (-S[i], C[i]) (module doc); the sums run from the
    tip down.
    """
    n = lengths.size
    C, S, phi = np.empty(n), np.empty(n), np.empty(n)
    acc = 0.0
    for i in range(n):
        acc += q[i]
        phi[i] = acc
    c = s = 0.0
    for i in range(n - 1, -1, -1):
        c += lengths[i] * math.cos(phi[i])
        s += lengths[i] * math.sin(phi[i])
        C[i], S[i] = c, s
    return C, S


@kernel
def tip(q: np.ndarray, lengths: np.ndarray) -> tuple[float, float]:
    """The end-effector position (x, y) = (C_1, S_1) (eq. 1), m, as two floats."""
    C, S = chain_sums(q, lengths)
    return C[0], S[0]


@kernel
def manipulability_index(q: np.ndarray, lengths: np.ndarray) -> float:
    """Yoshikawa's index w = sqrt(det(J J^T)) (sec. 2.2), m^2 for the position task."""
    a, b, d = gram(*chain_sums(q, lengths))
    return math.sqrt(max(a * d - b * b, 0.0))


@kernel
def tips(Q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """`tip` of every row of Q (N, n): (N, 2), m."""
    out = np.empty((Q.shape[0], 2))
    for k in range(Q.shape[0]):
        out[k, 0], out[k, 1] = tip(Q[k], lengths)
    return out


@kernel
def manipulability_indices(Q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """`manipulability_index` of every row of Q (N, n): (N,), m^2."""
    out = np.empty(Q.shape[0])
    for k in range(Q.shape[0]):
        out[k] = manipulability_index(Q[k], lengths)
    return out


@kernel
def gram(C: np.ndarray, S: np.ndarray) -> tuple[float, float, float]:
    """G = J J^T = [[a, b], [b, d]] from the chain sums: (a, b, d), m^2."""
    a = b = d = 0.0
    for i in range(C.size):
        a += S[i] * S[i]
        b -= S[i] * C[i]
        d += C[i] * C[i]
    return a, b, d


@kernel
def manipulability_gradient_from(C: np.ndarray, S: np.ndarray, a: float, b: float, d: float) -> np.ndarray:
    """dw/dq_k = w tr(G^-1 dJ_k J^T) from the chain sums and G = [[a, b], [b, d]].

    dG/dq_k = dJ_k J^T + J dJ_k^T, so 1/2 tr(G^-1 dG_k) = tr(G^-1 M_k) with M_k = dJ_k J^T;
    with J[:, i] = (-S_i, C_i), dJ_k[:, i] = -(C_m, S_m), m = max(i, k), and the explicit
    G^-1 = [[d, -b], [-b, a]] / w^2: tr(G^-1 M_k) = (d M00 - b (M01 + M10) + a M11) / w^2.
    Zeros at a singularity (w < 1e-12), where the gradient is undefined.
    """
    n = C.size
    grad = np.zeros(n)
    det = a * d - b * b
    w = math.sqrt(max(det, 0.0))
    if w < 1e-12:
        return grad
    for k in range(n):
        # sum over i of (C_m, S_m) x (S_i, C_i), m = max(i, k): (C_k, S_k) for i < k, else (C_i, S_i).
        m00 = m01 = m10 = m11 = 0.0
        for i in range(n):
            cm, sm = (C[k], S[k]) if i < k else (C[i], S[i])
            m00 += cm * S[i]
            m01 -= cm * C[i]
            m10 += sm * S[i]
            m11 -= sm * C[i]
        grad[k] = w * ((d * m00 - b * (m01 + m10) + a * m11) / det)
    return grad


@dataclass(frozen=True)
class PlanarArm:
    """Geometry and mass properties of a planar nR arm.

    lengths: link lengths L_i (m); masses: link masses m_i (kg); com: distance of link i's
    centre of mass from joint i (m); inertia: link inertia about its centre of mass, about z
    (kg m^2); joint_limits: (n, 2) array of [lower, upper] (rad).
    """

    lengths: np.ndarray
    masses: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    joint_limits: np.ndarray

    @classmethod
    def from_lengths(cls, lengths, masses, com=None, inertia=None, joint_limits=None) -> "PlanarArm":
        """Default to thin rods: centre of mass at L/2 and I = m L^2 / 12."""
        lengths = np.asarray(lengths, dtype=float)
        masses = np.asarray(masses, dtype=float)
        n = lengths.size
        if masses.shape != (n,):
            raise ValueError(f"need {n} link masses, got {masses.size}")
        if np.any(lengths <= 0) or np.any(masses <= 0):
            raise ValueError("link lengths and masses must be positive")
        com = lengths / 2 if com is None else np.asarray(com, dtype=float)
        inertia = masses * lengths**2 / 12 if inertia is None else np.asarray(inertia, dtype=float)
        if joint_limits is None:
            joint_limits = np.tile([-np.pi, np.pi], (n, 1))
        joint_limits = np.asarray(joint_limits, dtype=float).reshape(n, 2)
        if np.any(joint_limits[:, 0] >= joint_limits[:, 1]):
            raise ValueError("each joint limit needs lower < upper")
        return cls(lengths, masses, com, inertia, joint_limits)

    @property
    def n(self) -> int:
        return self.lengths.size

    def chain_sums(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(C, S) of `chain_sums` for this arm's link lengths."""
        return chain_sums(np.asarray(q, dtype=float), self.lengths)

    def link_points(self, q) -> np.ndarray:
        """(n+1, 2) positions of the base, every joint and the end effector (m)."""
        phi = np.cumsum(q)
        steps = self.lengths[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        return np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])

    def fk(self, q) -> np.ndarray:
        """End-effector position x = f(q) (eq. 1), m."""
        return np.array(tip(np.asarray(q, dtype=float), self.lengths))

    def tool_kinematics(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Tool position x (N, 2) and manipulability w (N,) of the joint rows q (N, n): `tips` and
        `manipulability_indices`, float for float what fk and manipulability give row by row."""
        q = np.array(np.atleast_2d(q), dtype=float)   # own, writable, C order: the kernels' one specialisation
        return tips(q, self.lengths), manipulability_indices(q, self.lengths)

    def jacobian(self, q) -> np.ndarray:
        """Analytic 2 x n position Jacobian J = dx/dq (eq. 2): column i is (-S_i, C_i)."""
        C, S = self.chain_sums(q)
        return np.array([-S, C])

    def jacobian_derivatives(self, q) -> np.ndarray:
        """(n, 2, n) array D with D[k] = dJ/dq_k, analytic.

        Column i of J depends on phi_j for j >= i only, and dphi_j/dq_k = 1 for k <= j, so
        d J[:, i]/dq_k sums the second derivatives over links j >= max(i, k).
        """
        C, S = self.chain_sums(q)
        n = len(C)
        return np.array([[[-C[max(i, k)] for i in range(n)], [-S[max(i, k)] for i in range(n)]]
                         for k in range(n)])

    def jacobian_dot(self, q, qd) -> np.ndarray:
        """dJ/dt = sum_k dJ/dq_k qd_k."""
        return np.tensordot(np.asarray(qd, dtype=float), self.jacobian_derivatives(q), axes=1)

    def manipulability(self, q) -> float:
        """Yoshikawa's index w = sqrt(det(J J^T)) (sec. 2.2), m^2 for this position-only task.

        Table 1 of the paper prints it in cm^2 (1 m^2 = 1e4 cm^2).
        """
        return manipulability_index(np.asarray(q, dtype=float), self.lengths)

    def manipulability_gradient(self, q) -> np.ndarray:
        """Analytic gradient dw/dq (the vector z of eq. 11).

        dw/dq_k = 1/2 w sum_ij [G^-1]_ij (kJ'_i J_j^T + kJ'_j J_i^T), with G = J J^T, J_i
        the i-th row of J and kJ'_i its derivative w.r.t. q_k. The paper prints the second
        factors primed, (kJ'_i kJ'_j^T + ...): that is a misprint, a finite-difference check
        (test_robot_model) agrees with the unprimed form used here, which equals
        1/2 w tr(G^-1 dG/dq_k). Undefined at a singularity (w = 0): returns zeros there.
        """
        C, S = self.chain_sums(q)
        return manipulability_gradient_from(C, S, *gram(C, S))

    def com_jacobians(self, q) -> np.ndarray:
        """(n, 2, n) linear Jacobians of each link's centre of mass (for the dynamics, eq. 12-13)."""
        phi = np.cumsum(q)
        n = self.n
        out = np.zeros((n, 2, n))
        for link in range(n):
            # Lever of joint i on the COM of `link`: full links i..link-1 plus the COM offset.
            lev = np.concatenate([self.lengths[:link], [self.com[link]]])
            s = lev * np.sin(phi[: link + 1])
            c = lev * np.cos(phi[: link + 1])
            out[link, 0, : link + 1] = -np.cumsum(s[::-1])[::-1]
            out[link, 1, : link + 1] = np.cumsum(c[::-1])[::-1]
        return out

    def com_positions(self, q) -> np.ndarray:
        """(n, 2) centre-of-mass positions of the links (m)."""
        pts = self.link_points(q)
        phi = np.cumsum(q)
        return pts[:-1] + self.com[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)

    @cached_property
    def _limits(self) -> list[tuple[float, float]]:
        return [tuple(lim) for lim in self.joint_limits.tolist()]

    def clip_to_limits(self, q) -> np.ndarray:
        return np.clip(np.asarray(q, dtype=float), self.joint_limits[:, 0], self.joint_limits[:, 1])

    def within_limits(self, q: list[float]) -> bool:
        return all(lo <= v <= hi for v, (lo, hi) in zip(q, self._limits))

    def self_motion(self, p, tool_angle: float) -> list[list[float]]:
        """3R only: the joint vectors (0, 1 or 2, elbow down and up) that put the tool at p with the
        last link at tool_angle phi, within the joint limits. The wrist is p - L3 (cos phi, sin phi);
        the first two links reach it as a 2R arm (law of cosines); q3 = phi - q1 - q2, wrapped."""
        if self.n != 3:
            raise ValueError(f"the self-motion is parametrised by the tool angle for a 3R arm, got {self.n}R")
        l1, l2, l3 = self.lengths.tolist()
        wx, wy = float(p[0]) - l3 * math.cos(tool_angle), float(p[1]) - l3 * math.sin(tool_angle)
        c2 = (wx * wx + wy * wy - l1 * l1 - l2 * l2) / (2 * l1 * l2)
        if abs(c2) > 1.0:
            return []
        out = []
        for q2 in {math.acos(c2), -math.acos(c2)}:
            q1 = math.atan2(wy, wx) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
            q1 = math.remainder(q1, 2 * math.pi)
            q = [q1, q2, math.remainder(tool_angle - q1 - q2, 2 * math.pi)]
            if self.within_limits(q):
                out.append(q)
        return out

    def max_manipulability(self, p, samples: int = 3600) -> tuple[float, list[float]]:
        """3R only: the largest index w over the self-motion at tool position p, within the joint
        limits, and its joint vector; (nan, []) if no pose reaches p. The tool angle is scanned
        at 2 pi / samples, then again at 1/100 of that around the best one."""
        def best(angles):
            return max(((self.manipulability(q), q) for a in angles for q in self.self_motion(p, a)),
                       default=(math.nan, []), key=lambda wq: wq[0])

        step = 2 * math.pi / samples
        w, q = best(i * step for i in range(samples))
        if not q:
            return w, q
        phi = tool_angle(q)
        return max((w, q), best(phi + (i - 100) * step / 100 for i in range(201)), key=lambda wq: wq[0])
