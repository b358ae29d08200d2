"""Tune the joint PID gains by SQP on the simulated plant (sec. 4: "parallel form PID controller
gains are tuned using ... Sequential Quadratic Programming").

Short experiments on the real Plant (arm + motors + servo), each from rest with the gravity
pre-load, every joint at once:
- move: a smooth quintic of MOVE_RAD in MOVE_S (commanded with its velocity, as the loop does);
- step: a STEP_RAD step of the command (about 1 mm at the tool: a large force-loop correction);
- load: a 10 N force on the tool switched on, like a contact's, with the command held.
Move and step run at every pose (default: the two ends of the task of Table 1, where joint 1's
inertia differs most), the load at the first. The cost is the ITAE of the joint errors, each
experiment's normalised by its amplitude (the load's by STEP_RAD). SLSQP minimises it over
(kp, ki, kd) per joint subject to
- overshoot <= overshoot_max after the move and on the step at every pose (well damped);
- a voltage peak <= voltage_fraction V_max (no saturation on corrections this small);
- the load deflection reduced to <= load_recovery_max of its peak by the end of the load
  experiment: the integral action that holds contact loads. Without this constraint ITAE on a
  short horizon trades the integrator away (SLSQP drives ki to 0).
The derivative filter and the anti-windup gain are fixed inputs, not tuned.
"""
from __future__ import annotations

import re
import textwrap
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from avic_control.plant.robot import Plant
from avic_control.robot_model import PlanarArm
from avic_control.timebase import seconds
from avic_ros.progress import Progress

# Rows 1 and 17 of Table 1 (DLS + singularity avoidance): the ends of the flat-surface task.
DEFAULT_POSES = ((-0.85, 2.16, 0.39), (-1.98, 0.85, 1.23))
MOVE_RAD, MOVE_S, MOVE_RUN_S = 0.02, 0.1, 0.13
STEP_RAD, STEP_RUN_S = 0.002, 0.06
LOAD_N = (-7.07, 7.07)  # 10 N ON the tool, up and back: loads all three joints (1-3 N m)
LOAD_AT_S, LOAD_RUN_S = 0.01, 0.16
GAIN_UPPER = {"kp": 2000.0, "ki": 50000.0, "kd": 10.0}  # V/rad, V/(rad s), V s/rad
GAIN_LOWER = {"kp": 20.0, "ki": 0.0, "kd": 0.0}
INITIAL = {"kp": 300.0, "ki": 3000.0, "kd": 1.0}
SQP_MARGIN = 0.9


class _Load:
    """Free space, then a constant force on the tool from `at` (s) on."""

    def __init__(self, force, at: float):
        self.force = np.asarray(force, dtype=float)
        self.at = at

    def force_on_tool(self, t, p):
        return self.force if t >= self.at else np.zeros(2)


def arm_from_config(arm_cfg: dict) -> PlanarArm:
    """PlanarArm from robot.arm (lengths_m, masses_kg; optional com_m, inertia_kg_m2, joint_limits_rad)."""
    return PlanarArm.from_lengths(arm_cfg["lengths_m"], arm_cfg["masses_kg"], arm_cfg.get("com_m"),
                                  arm_cfg.get("inertia_kg_m2"), arm_cfg.get("joint_limits_rad"))


def _quintic(t: float) -> tuple[float, float]:
    s = min(t / MOVE_S, 1.0)
    return (MOVE_RAD * s**3 * (10 - 15 * s + 6 * s**2),
            MOVE_RAD / MOVE_S * 30 * s**2 * (1 - s) ** 2)


def _run(robot_cfg, arm, gains, q0, environment, duration, reference, period_ns) -> dict:
    """Sampled t (k,), q_ref, q, voltage (k, n) of one experiment, one sample per control period
    period_ns (integer ns); reference(t) -> (offset, rate)."""
    cfg = dict(robot_cfg, servo=dict(robot_cfg.get("servo", {}), **gains))
    plant = Plant.from_config(cfg, arm, environment, q0, period_ns)
    xi = seconds(period_ns)
    steps = int(round(duration / xi))
    t = np.arange(steps) * xi
    q_ref = np.empty((steps, arm.n))
    q = np.empty((steps, arm.n))
    voltage = np.empty((steps, arm.n))
    qd_ref = np.empty(arm.n)
    for k in range(steps):
        offset, rate = reference(t[k])
        q_ref[k] = q0 + offset
        qd_ref[:] = rate
        q[k] = plant.q
        voltage[k] = plant.motor_voltage
        plant.step(q_ref[k], qd_ref)
    return {"t": t, "q_ref": q_ref, "q": q, "voltage": voltage, "step_gain": plant.servo.step_gain}


def joint_test(robot_cfg: dict, gains: dict, period_ns: int, poses=None) -> dict:
    """Run the experiments at the control period period_ns (integer ns): {"poses", "move": [per
    pose], "step": [per pose], "load"}."""
    arm = arm_from_config(robot_cfg["arm"])
    poses = np.atleast_2d(np.asarray(DEFAULT_POSES if poses is None else poses, dtype=float))
    if poses.shape[1] != arm.n:
        raise ValueError(f"tuning poses need {arm.n} joint angles each, got shape {poses.shape}")
    free = _Load(np.zeros(2), 0.0)
    return {
        "poses": poses,
        "move": [_run(robot_cfg, arm, gains, q0, free, MOVE_RUN_S, _quintic, period_ns)
                 for q0 in poses],
        "step": [_run(robot_cfg, arm, gains, q0, free, STEP_RUN_S, lambda t: (STEP_RAD, 0.0),
                      period_ns) for q0 in poses],
        "load": _run(robot_cfg, arm, gains, poses[0], _Load(LOAD_N, LOAD_AT_S), LOAD_RUN_S,
                     lambda t: (0.0, 0.0), period_ns),
    }


def _itae(run: dict, amplitude: float, t0: float = 0.0) -> float:
    t = run["t"]
    dt = t[1] - t[0]
    err = np.abs(run["q_ref"] - run["q"])
    return float(np.sum(np.clip(t - t0, 0.0, None)[:, None] * err) * dt / amplitude)


def evaluate(runs: dict) -> dict:
    """Cost (ITAE, s^2), worst overshoots after the move and on the step, peak voltage (V),
    slowest step rise time (10-90 %, s), load recovery (final / peak load deflection)."""
    moves, steps, load = runs["move"], runs["step"], runs["load"]
    cost = (sum(_itae(r, MOVE_RAD) for r in moves) + sum(_itae(r, STEP_RAD) for r in steps)
            + _itae(load, STEP_RAD, LOAD_AT_S))
    overshoot_move = np.max([np.max(r["q"] - r["q_ref"][-1], axis=0) for r in moves], axis=0) / MOVE_RAD
    rises = [(r["q"] - r["q"][0]) / STEP_RAD for r in steps]
    overshoot_step = np.max([np.max(rise, axis=0) for rise in rises], axis=0) - 1.0
    t = steps[0]["t"]
    rise_time = np.max([[t[np.argmax(c >= 0.9)] - t[np.argmax(c >= 0.1)] if np.any(c >= 0.9) else np.inf
                         for c in rise.T] for rise in rises], axis=0)
    # The voltage peaks in the first substep after the step, the derivative kick: computed
    # exactly (e is the step there); the sampled voltages cover the rest.
    kick = max(np.max(r["step_gain"] * STEP_RAD + np.abs(r["voltage"][0])) for r in steps)
    sampled = max(np.max(np.abs(r["voltage"])) for r in (*moves, *steps, load))
    deflection = np.abs(load["q_ref"] - load["q"])
    recovery = deflection[-1] / np.maximum(np.max(deflection, axis=0), 1e-9)
    return {"cost": cost, "overshoot_move": overshoot_move, "overshoot_step": overshoot_step,
            "peak_voltage": float(max(sampled, kick)), "rise_time_s": rise_time,
            "load_recovery": recovery}


def _gains(x: np.ndarray, n: int, fixed: dict) -> dict:
    g = x.reshape(3, n) * np.array([[GAIN_UPPER[k]] for k in ("kp", "ki", "kd")])
    return {"kp": g[0].tolist(), "ki": g[1].tolist(), "kd": g[2].tolist(), **fixed}


def tune_pid(robot_cfg: dict, period_ns: int, poses=None, overshoot_max: float = 0.02, voltage_fraction: float = 0.8,
             load_recovery_max: float = 0.5, derivative_filter_s: float = 1e-3,
             anti_windup: float = 100.0, maxiter: int = 25, verbose: bool = False, progress: bool = False) -> dict:
    """SLSQP over (kp, ki, kd) per joint, the experiments run at the control period period_ns
    (integer ns); returns the `servo:` section (gains + fixed filter/anti-windup).

    Variables are the gains scaled by their upper bounds. Results are cached by x, so the cost
    and the constraints (and their finite-difference gradients) share one simulation per point.
    The overshoots are maxima over samples (not smooth), so SLSQP may end hovering just outside
    an active bound: it works to SQP_MARGIN of each bound, and the answer is the cheapest point
    it evaluated that meets the real bounds. progress: its iterations on stderr (progress.Progress,
    the experiments run so far and the best cost that meets the bounds).
    """
    n = len(robot_cfg["arm"]["lengths_m"])
    fixed = {"derivative_filter_s": float(derivative_filter_s), "anti_windup": float(anti_windup)}
    v_max = float(robot_cfg["motor"].get("voltage_limit_v", 24.0))
    cache: dict[bytes, tuple[np.ndarray, dict]] = {}

    def result(x):
        key = np.round(x, 12).tobytes()
        if key not in cache:
            g = _gains(np.clip(x, 0.0, None), n, fixed)
            cache[key] = (x.copy(), evaluate(joint_test(robot_cfg, g, period_ns, poses)))
            bar.set(bar.n)   # a line a second in a log, also within an iteration
        return cache[key][1]

    def line(done, wall_s):
        return (f"SLSQP iteration {done:g} of at most {maxiter}, {len(cache)} gain sets tried ({wall_s:.0f} s)")

    def constraints(x, margin=1.0):
        r = result(x)
        return np.concatenate([margin * overshoot_max - r["overshoot_move"],
                               margin * overshoot_max - r["overshoot_step"],
                               margin * load_recovery_max - r["load_recovery"],
                               [margin - r["peak_voltage"] / (voltage_fraction * v_max)]])

    names = ("kp", "ki", "kd")
    x0 = np.concatenate([np.full(n, INITIAL[k] / GAIN_UPPER[k]) for k in names])
    bounds = [(GAIN_LOWER[k] / GAIN_UPPER[k], 1.0) for k in names for _ in range(n)]
    with Progress("tune-pid", maxiter, unit="iterations", enabled=progress, line=line) as bar:
        sol = minimize(lambda x: result(x)["cost"], x0, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "ineq", "fun": constraints, "args": (SQP_MARGIN,)}],
                       options={"maxiter": maxiter, "eps": 1e-4, "ftol": 1e-5, "disp": verbose},
                       callback=lambda xk: bar.update(1))
    feasible = [(r["cost"], x) for x, r in cache.values()
                if np.all(constraints(x) >= 0) and all(lo <= v <= hi for v, (lo, hi) in zip(x, bounds))]
    if not feasible:
        raise RuntimeError(f"PID tuning found no feasible gains: {sol.message}")
    return _gains(min(feasible, key=lambda c: c[0])[1], n, fixed)


def tuning_summary(robot_cfg: dict, gains: dict, period_ns: int, poses=None, overshoot_max: float = 0.02,
                   voltage_fraction: float = 0.8, load_recovery_max: float = 0.5) -> str:
    """How the gains were obtained and how they do, as lines for write_gains' comment.

    Pass the period and the constraint values given to tune_pid; the results are measured again here.
    """
    r = evaluate(joint_test(robot_cfg, gains, period_ns, poses))
    pct = lambda a: "/".join(f"{100 * v:.1f}" for v in a)  # noqa: E731
    text = (
        f"Written by `avic tune-pid` (avic_sim.pid_tuning.tune_pid): SLSQP on the real plant from rest"
        f" at {'the ends of the task (Table 1 rows 1 and 17)' if poses is None else 'the given poses'}."
        f" Cost: ITAE of the joint errors on a {MOVE_RAD} rad quintic move in {MOVE_S} s, a {STEP_RAD}"
        f" rad step and a {np.hypot(*LOAD_N):.0f} N tool load. Constraints: overshoot <="
        f" {100 * overshoot_max:g} %, peak voltage <= {voltage_fraction:g} V_max, load deflection left"
        f" after {LOAD_RUN_S - LOAD_AT_S:g} s <= {100 * load_recovery_max:g} %. Result: ITAE"
        f" {r['cost']:.3g} s^2; overshoot move {pct(r['overshoot_move'])} %, step"
        f" {pct(r['overshoot_step'])} %; step rise time (10-90 %)"
        f" {'/'.join(f'{1e3 * v:.0f}' for v in r['rise_time_s'])} ms; peak voltage"
        f" {r['peak_voltage']:.1f} V; load deflection left {pct(r['load_recovery'])} %.")
    units = ("kp V/rad, ki V/(rad s), kd V s/rad; derivative_filter_s: time constant of the derivative's"
             " filter (s); anti_windup: back-calculation gain (1/s). Both fixed, not tuned.")
    return "\n".join(textwrap.wrap(text, 94) + textwrap.wrap(units, 94))


def write_gains(path, gains: dict, comment: str | None = None) -> None:
    """Replace the top-level `servo:` block of a robot.yaml-like file (appended if absent).

    Only that block (with the comment lines directly above it) is rewritten, so the rest of the
    file keeps its comments; `comment` lines (e.g. tuning_summary's) go just above `servo:`.
    """
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    lines = [f"# {c}" for c in (comment.splitlines() if comment else [])]
    lines.append("servo:")
    for key in ("kp", "ki", "kd"):
        lines.append(f"  {key}: [{', '.join(f'{float(v):.6g}' for v in gains[key])}]")
    for key in ("derivative_filter_s", "anti_windup"):
        lines.append(f"  {key}: {float(gains[key]):.6g}")
    block = "\n".join(lines) + "\n"
    # The block: comment lines directly above `servo:`, `servo:` and its indented lines.
    pattern = re.compile(r"(?:^#[^\n]*\n)*^servo:[^\n]*\n(?:[ \t][^\n]*\n)*", re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text, count=1)
    else:
        text = text + ("" if text.endswith("\n") or not text else "\n") + block
    path.write_text(text)
