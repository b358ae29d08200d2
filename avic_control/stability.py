"""Stability of the AVIC update rate gamma: the paper's bound and the loop actually implemented.

Paper (sec. 3.3): with e^{-xi s} ~ 1 - xi s the characteristic equation becomes
xi m s^3 + b xi s^2 + k_e xi (1 - gamma) s + k_e gamma = 0 (eq. 48), and Routh-Hurwitz gives
0 < gamma < b xi / (b xi + m) (eq. 51), independent of k_e.

Here the limit is computed from the discrete-time closed loop that runs, by linearising its
one-step map z_{k+1} = Phi(z_k) at a contact equilibrium (f_e = f_d, psi = 0) with central
differences of the very code the simulator and the nodes run, and asking for a spectral
radius below 1. Two loops are analysed:
- ideal servo: the tool reaches x_c one control period later (the outer loop alone);
- full loop: F/T filter + AVIC + DLS IK + PID servo + DC motors + arm dynamics + contact.
gamma enters the map affinely (psi_k = psi_{k-1} + gamma (f_d - f_e)_{k-1} / b), so each
stiffness needs one linearisation per axis and the limit is found by bisection on
eigenvalues alone. The analysis holds the contact point still, zeroes Coulomb friction (not
differentiable at rest; dropping it removes damping, so the result is conservative) and sensor
noise and the tool's weight (uncompensated, a constant force in base_link: it moves the
equilibrium, which the free tangential axis then never reaches, not the linear dynamics), and
uses plain DLS (the normalised null-space step of eq. 11 is not differentiable at its
optimum). Eigenvalues at 1 that gamma does not move (the free tangential impedance axis,
the IK self-motion) are marginal integrators and count as stable.
"""
from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from avic_control.build import build_task
from avic_control.impedance import AdaptiveImpedance
from avic_control.loop import ClosedLoop
from avic_control.plant.environment import Environment, StiffnessSchedule
from avic_control.scenario import Scenario, build_environment

MARGIN = 1e-6  # |lambda| above 1 + MARGIN counts as unstable (finite-difference noise is ~1e-9)


def paper_bound(m: float, b: float, xi: float) -> float:
    """Eq. 51: gamma < b xi / (b xi + m)."""
    return b * xi / (b * xi + m)


def _jacobian(fun, z0: np.ndarray, rel: float = 1e-8) -> np.ndarray:
    h = rel * np.maximum(1.0, np.abs(z0))
    cols = []
    for i in range(z0.size):
        dz = np.zeros_like(z0)
        dz[i] = h[i]
        cols.append((fun(z0 + dz) - fun(z0 - dz)) / (2 * h[i]))
    return np.column_stack(cols)


def _spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _limit(A0: np.ndarray, A1: np.ndarray, hi: float = 4.0, iters: int = 40) -> float:
    """Largest gamma (common to both axes) with rho(A0 + gamma A1) <= 1 + MARGIN, by bisection."""
    def stable(g):
        return _spectral_radius(A0 + g * A1) <= 1 + MARGIN

    if stable(hi):
        return hi
    lo = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


@dataclass(frozen=True)
class AxisModel:
    """A_gamma = A0 + gamma_x Ax + gamma_y Ay for one environment stiffness."""

    k_e: float
    A0: np.ndarray
    Ax: np.ndarray
    Ay: np.ndarray

    def radius(self, gamma) -> float:
        g = np.broadcast_to(np.asarray(gamma, float), (2,))
        return _spectral_radius(self.A0 + g[0] * self.Ax + g[1] * self.Ay)

    def limit(self) -> float:
        return _limit(self.A0, self.Ax + self.Ay)


def _affine(step_of_gamma, z0: np.ndarray, k_e: float) -> AxisModel:
    A = {g: _jacobian(lambda z, g=g: step_of_gamma(z, np.array(g, float)), z0)
         for g in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))}
    A0 = A[(0.0, 0.0)]
    return AxisModel(k_e, A0, A[(1.0, 0.0)] - A0, A[(0.0, 1.0)] - A0)


# --- ideal servo -----------------------------------------------------------------------------

def ideal_servo_model(scenario: Scenario, k_e: float, M=None, B=None) -> AxisModel:
    """Outer loop alone: f_e,k = k_e ((x_c,k-1 - x_e) . n) n, x_c from AdaptiveImpedance."""

    a = scenario.avic
    task = dataclasses.replace(build_task(scenario), velocity=np.zeros(2))
    ctrl = AdaptiveImpedance(task, a["M"] if M is None else M, a["B"] if B is None else B,
                             a["K_free"], [0.0, 0.0], a["delta_x_e_m"],
                             contact_threshold=scenario.force["contact_threshold_N"],
                             period_ns=scenario.period_ns)
    n, x_s, f_d = task.normal, task.start, task.desired_wrench()
    pen = task.desired_force / k_e
    e_eq = (a["delta_x_e_m"] - pen) * n  # x_c = x_e' - e = x_s + pen n
    z0 = np.concatenate([e_eq, np.zeros(6), x_s + pen * n])

    def step(z, gamma):
        ctrl.state = z[:8].copy()
        ctrl.gamma = gamma
        f_e = k_e * ((z[8:10] - x_s) @ n) * n
        x_c = ctrl.step(0.0, f_e, f_d)
        return np.concatenate([ctrl.state, x_c])

    return _affine(step, z0, k_e)


# --- full loop -------------------------------------------------------------------------------

def _analysis_scenario(scenario: Scenario) -> Scenario:
    """Contact point held still, no sensor noise, no Coulomb friction, no tool weight, plain DLS."""
    robot = copy.deepcopy(scenario.robot)
    robot["friction"]["coulomb_Nm"] = [0.0] * len(robot["friction"]["coulomb_Nm"])
    robot["tool"]["mass_kg"] = 0.0
    return dataclasses.replace(
        scenario,
        trajectory={**scenario.trajectory, "velocity_m_s": [0.0, 0.0]},
        sensor={**scenario.sensor, "noise_std_N": 0.0},
        robot=robot,
    )


def _get_state(loop) -> np.ndarray:
    return np.concatenate([loop.plant.state, loop.processor.state, loop.controller.state, loop.ik.state])


def _set_state(loop, z: np.ndarray) -> None:
    i = 0
    for part in (loop.plant, loop.processor, loop.controller, loop.ik):
        size = part.state.size
        part.state = z[i:i + size].copy()
        i += size


def full_loop_model(scenario: Scenario, k_e: float, settle_s: float = 1.0) -> AxisModel:
    """Linearise the complete discrete loop at its contact equilibrium for stiffness k_e.

    The equilibrium is reached with the classical loop, whose reference (eq. 26) with
    k_e_nominal = k_e gives f_e = f_d exactly at rest; AVIC then takes over the same plant,
    filter and IK state with psi = 0 and e = x_e' - x_c, which is AVIC's equilibrium too.
    """
    sc = _analysis_scenario(scenario)
    sc_cl = dataclasses.replace(sc, classical={**sc.classical, "k_e_nominal": k_e})
    surface = build_environment(sc).surface
    env = Environment(surface, StiffnessSchedule([0.0], [k_e]))
    settle = ClosedLoop(sc_cl, "classical", "dls", environment=env)
    x_c = settle.run(max(int(settle_s / sc.period_s), 1))["x_c"][-1]   # fill: step()'s numbers, compiled
    loop = ClosedLoop(sc, "avic", "dls", environment=env)
    loop.plant.state = settle.plant.state
    loop.plant.step_index = k0 = settle.plant.step_index
    loop.processor = settle.processor
    loop.ik.state = settle.ik.state.copy()
    ctrl = loop.controller
    ctrl.state = np.zeros_like(ctrl.state)
    ctrl.state[:2] = ctrl.estimated_surface(0.0) - x_c

    def step(z, gamma):
        # The same loop object is reused: every piece of state that evolves is in z.
        _set_state(loop, z)
        loop.plant.step_index = k0
        loop.controller.gamma = gamma
        loop.step()
        return _get_state(loop)

    return _affine(step, _get_state(loop), k_e)


@dataclass(frozen=True)
class StabilityReport:
    scenario: str
    xi: float
    M: list
    B: list
    paper_bound: list        # eq. 51 per axis
    ideal_servo_limit: dict  # k_e -> gamma limit (common to both axes)
    full_loop_limit: dict    # k_e -> gamma limit (common to both axes)

    @property
    def limit(self) -> float:
        """The actual limit: the smallest full-loop limit over the stiffness range."""
        return min(self.full_loop_limit.values())

    def to_dict(self) -> dict:
        return {
            "scenario": self.scenario, "xi_s": self.xi, "M": self.M, "B": self.B,
            "paper_bound_eq51": self.paper_bound,
            "ideal_servo_limit": {str(k): v for k, v in self.ideal_servo_limit.items()},
            "full_loop_limit": {str(k): v for k, v in self.full_loop_limit.items()},
            "actual_limit": self.limit,
        }


def stiffness_range(scenario: Scenario) -> list:
    """The distinct stiffness values of the schedule, ascending."""
    return sorted(set(float(k) for k in scenario.stiffness_values))


def analyse(scenario: Scenario) -> StabilityReport:
    a = scenario.avic
    xi = scenario.period_s
    M, B = list(map(float, a["M"])), list(map(float, a["B"]))
    ks = stiffness_range(scenario)
    return StabilityReport(
        scenario=scenario.name, xi=xi, M=M, B=B,
        paper_bound=[paper_bound(m, b, xi) for m, b in zip(M, B)],
        ideal_servo_limit={k: ideal_servo_model(scenario, k).limit() for k in ks},
        full_loop_limit={k: full_loop_model(scenario, k).limit() for k in ks},
    )


_MODELS: dict = {}


def model_key(scenario: Scenario) -> str:
    """What the full-loop models depend on: the scenario but gamma, every float to full precision
    (an array's str() kept 8 decimals, so two B values closer than that shared a model)."""
    def exact(value):
        return value.tolist() if isinstance(value, np.ndarray) else str(value)

    return json.dumps([{k: v for k, v in scenario.raw.items() if k != "avic"},
                       {k: v for k, v in scenario.avic.items() if k != "gamma"}], sort_keys=True, default=exact)


def _models_cached(key: str, scenario: Scenario) -> tuple:
    """Full-loop models per stiffness; gamma does not change them, so they are kept per scenario."""
    if key not in _MODELS:
        _MODELS[key] = tuple(full_loop_model(scenario, k) for k in stiffness_range(scenario))
    return _MODELS[key]


class UnstableGammaError(ValueError):
    """gamma outside the stability region of the implemented loop."""


def check_gamma(scenario: Scenario, gamma) -> None:
    """Refuse a gamma that the discrete full-loop analysis finds unstable (both numbers given)."""
    g = np.broadcast_to(np.asarray(gamma, float), (2,))
    if np.any(g < 0) or not np.all(np.isfinite(g)):
        raise UnstableGammaError(f"gamma must be finite and >= 0, got {g.tolist()}")
    models = _models_cached(model_key(scenario), scenario)
    worst = max(models, key=lambda mdl: mdl.radius(g))
    rho = worst.radius(g)
    if rho > 1 + MARGIN:
        xi = scenario.period_s
        bounds = [paper_bound(m, b, xi) for m, b in zip(scenario.avic["M"], scenario.avic["B"])]
        limit = min(mdl.limit() for mdl in models)
        raise UnstableGammaError(
            f"gamma = {g.tolist()} is unstable for scenario {scenario.name!r}: the discrete closed loop "
            f"(servo, IK, F/T filter included) has spectral radius {rho:.6f} > 1 at k_e = {worst.k_e:g} N/m; "
            f"its actual limit is gamma < {limit:.4g} (both axes), the paper's eq. 51 bound is "
            f"gamma < {min(bounds):.4g}")
