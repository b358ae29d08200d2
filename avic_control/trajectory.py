"""Task reference: the nominal contact point moving along the surface and the desired force."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from avic_control.jit import kernel


@kernel
def surface_point_at(start: np.ndarray, velocity: np.ndarray, normal: np.ndarray, t: float,
                     depth: float) -> tuple[float, float]:
    """x_e(t) + depth n = start + velocity t + depth n (m), two floats: the controllers' reference."""
    return (start[0] + velocity[0] * t + depth * normal[0], start[1] + velocity[1] * t + depth * normal[1])


@dataclass(frozen=True)
class SurfaceTask:
    """Nominal contact point x_e(t) = start + velocity t on the surface, and f_d along the normal.

    `normal` is the inward unit normal (into the material); the desired force the tool exerts
    is f_d = desired_force * normal (docs/conventions.md). The slope scenario's
    x = y = 15 + 0.75 t cm is such a path (X_e' != 0, X_e'' = 0).
    """

    start: np.ndarray
    velocity: np.ndarray
    normal: np.ndarray
    desired_force: float

    @classmethod
    def create(cls, start, velocity, normal, desired_force) -> "SurfaceTask":
        n = np.asarray(normal, dtype=float)
        if np.linalg.norm(n) == 0:
            raise ValueError("surface normal must be non-zero")
        return cls(np.array(start, dtype=float), np.array(velocity, dtype=float), n / np.linalg.norm(n),
                   float(desired_force))

    def surface_point(self, t: float) -> np.ndarray:
        return self.start + self.velocity * t

    @cached_property
    def path(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(start, velocity, normal): surface_point_at's arguments."""
        return self.start, self.velocity, self.normal

    def desired_wrench(self, desired_force: float | None = None) -> np.ndarray:
        """f_d as a base-frame vector (N) for a given magnitude (default: the task's)."""
        return (self.desired_force if desired_force is None else desired_force) * self.normal
