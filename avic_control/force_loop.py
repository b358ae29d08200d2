"""One step of the impedance_controller: input checks, force limit, desired force, outer loop.

The controller never acts on a non-finite wrench or on one older than `max_age_s`: it holds
the last command (mode `hold`). A force magnitude above `force_limit_N` makes it retract the
command by `retract_m` against the surface normal (mode `retract`) until the force falls
below half the limit. Leaving `hold` or `retract` rebases the outer loop on the command in
force, so it resumes without a jump. The batch simulator runs this same object.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avic_control.impedance import AdaptiveImpedance, ClassicalImpedance

MODES = ("contact", "free", "hold", "retract")


@dataclass
class StepResult:
    """One step's outputs. Read-only by convention: x_c may be the loop's own current command."""

    x_c: np.ndarray
    mode: str
    reason: str
    f_d: np.ndarray
    force_error: np.ndarray
    psi: np.ndarray


class ForceLoop:
    def __init__(self, controller: AdaptiveImpedance | ClassicalImpedance, max_age_s: float = 0.05,
                 force_limit_N: float = 300.0, retract_m: float = 0.005):
        if not max_age_s > 0 or not force_limit_N > 0 or not retract_m >= 0:
            raise ValueError("need max_age_s > 0, force_limit_N > 0 and retract_m >= 0")
        self.controller = controller
        self.task = controller.task
        self.max_age_s = float(max_age_s)
        self.force_limit_N = float(force_limit_N)
        self.retract_m = float(retract_m)
        self.f_d = self.task.desired_wrench()
        self.x_c = None
        self.mode = "free"
        self.t = 0.0
        self._paused = False

    def set_desired(self, f_d) -> None:
        """New desired force (vector the tool exerts, N); applied through the loop, no jump."""
        f_d = np.asarray(f_d, dtype=float)
        if f_d.shape != (2,) or not np.all(np.isfinite(f_d)):
            raise ValueError(f"desired force must be a finite 2-vector, got {f_d.tolist()}")
        if isinstance(self.controller, ClassicalImpedance) and self.x_c is not None:
            self.controller.rebase(self.t, self.x_c, f_d)
        self.f_d = f_d

    def step(self, t: float, wrench, now: float | None = None) -> StepResult:
        """wrench: force ON the tool (6,) stamped t; now: the node's clock (default t)."""
        self.t = t
        now = t if now is None else now
        fx, fy = float(wrench[0]), float(wrench[1])
        if self.x_c is None:
            self.x_c = self.task.surface_point(t).copy()
        if not (math.isfinite(fx) and math.isfinite(fy)):
            return self._pause("hold", "non-finite wrench")
        if now - t > self.max_age_s:
            return self._pause("hold", f"wrench {now - t:.3f} s old (max_age_s {self.max_age_s:g})")
        force = math.hypot(fx, fy)
        if force > self.force_limit_N or (self.mode == "retract" and force > 0.5 * self.force_limit_N):
            if self.mode != "retract":
                self.x_c = self.x_c - self.retract_m * self.task.normal
            return self._pause("retract", f"|f| = {force:.1f} N above force_limit_N {self.force_limit_N:g}")
        if self._paused:
            self.controller.rebase(t, self.x_c, self.f_d)
            self._paused = False
        self.x_c = self.controller.step(t, (-fx, -fy), self.f_d)
        self.mode = "contact" if getattr(self.controller, "in_contact", force >= 1.0) else "free"
        # x_c and force_error are new arrays every step: the result takes them without a copy.
        return StepResult(self.x_c, self.mode, "", self.f_d.copy(), self.controller.force_error,
                          self._psi())

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of the loop around the controller: (f_d, force_limit_N,
        paused). It runs step()'s normal path only: it stops at a paused loop or |f| above the
        limit."""
        return self.f_d, self.force_limit_N, self._paused

    def absorb_compiled(self, t: float, mode: str, x_c) -> None:
        """After loop.run_steps: its last step at t (s) left the mode and the command x_c (copied)."""
        self.t, self.mode, self.x_c = float(t), mode, np.array(x_c, dtype=float)

    def _pause(self, mode: str, reason: str) -> StepResult:
        self._paused = True
        self.mode = mode
        return StepResult(self.x_c.copy(), self.mode, reason, self.f_d.copy(),
                          self.controller.force_error.copy(), self._psi())

    def _psi(self) -> np.ndarray:
        return self.controller.psi.copy() if isinstance(self.controller, AdaptiveImpedance) else np.zeros(2)
