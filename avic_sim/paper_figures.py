"""Figures like the paper's, in its units (cm, N, s; matplotlib, Agg backend):

- `tracking_figure`: the pair of panels of Figs. 6-10, (a) position tracking, the commanded point x_c and
  the tool x against the surface profile with its crack or burr, (b) force tracking, f_e against
  f_d along the surface normal with the stiffness switches marked; several runs overlaid
  (classical and AVIC: Figs. 6 and 7 as one comparison);
- `manipulability_figure`: the index w over the run for DLS and DLS+SA, with Table 1's printed indices
  as points at the run's sample nearest each printed position (crack only: Table 1's run);
- `arm_figure`: the arm drawn at regular intervals over the surface, as Fig. 2's schematic draws it.

Each `*_figure` returns the matplotlib Figure (tests read its lines back); `write` saves it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from avic_control.scenario import build_arm, build_environment
from avic_sim import paper
from avic_sim.figures import pyplot, save_figure
from avic_sim.run_log import RunLog
from avic_sim.simulator import metrics_context

CM = 100.0


def surface_cm(log: RunLog, margin_m: float = 0.02) -> np.ndarray:
    """The surface profile under the run's tool path (cm): its tangential extent plus a margin."""
    surface = build_environment(log.scenario).surface
    s = [surface.coordinate(p) for p in (log.x[0], log.x[-1], log.x_c[0], log.x_c[-1])]
    return surface.polyline(min(s) - margin_m, max(s) + margin_m) * CM


def normal_forces(log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """(f_e, f_d) along the surface normal (N): the force the tool exerts, and the desired one."""
    n = metrics_context(log.scenario).normal
    return -log.wrench[:, :2] @ n, log.f_d @ n


def path_axes(log: RunLog) -> tuple[int, int]:
    """(horizontal, vertical) base_link axes of panel (a): the one along the surface horizontal
    (a wall with normal x: y across, x up, so that mm of penetration and the crack show)."""
    n = metrics_context(log.scenario).normal
    return (1, 0) if abs(n[0]) > abs(n[1]) else (0, 1)


def label(log: RunLog) -> str:
    return f"{'AVIC' if log.controller == 'avic' else 'classical'} + {log.ik.upper()}"


def tracking_figure(logs: list[RunLog], title: str):
    """Figs. 6-10's pair of panels for the runs of one scenario, overlaid."""
    plt = pyplot()
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.6]})
    h, v = path_axes(logs[0])
    profile = surface_cm(logs[0])
    ax_a.plot(profile[:, h], profile[:, v], "k-", lw=1.6, label="surface")
    for log, color in zip(logs, ("tab:red", "tab:blue", "tab:green")):
        ax_a.plot(log.x_c[:, h] * CM, log.x_c[:, v] * CM, "--", color=color, lw=0.9, label=f"x_c, {label(log)}")
        ax_a.plot(log.x[:, h] * CM, log.x[:, v] * CM, "-", color=color, lw=1.3, label=f"x, {label(log)}")
    ax_a.set_xlabel(f"{'xy'[h]} (cm)")
    ax_a.set_ylabel(f"{'xy'[v]} (cm)")
    ax_a.set_title("(a) position tracking", fontsize=9)
    ax_a.legend(fontsize=7, loc="best")
    f_d = normal_forces(logs[0])[1]
    ax_b.plot(logs[0].t, f_d, "k--", lw=1.0, label="f_d")
    for log, color in zip(logs, ("tab:red", "tab:blue", "tab:green")):
        ax_b.plot(log.t, normal_forces(log)[0], color=color, lw=1.1, label=f"f_e, {label(log)}")
    for ts in metrics_context(logs[0].scenario).switch_times:
        if ts <= logs[0].t[-1]:
            ax_b.axvline(ts, color="0.5", lw=0.8, ls=":")
    ax_b.set_xlabel("t (s)")
    ax_b.set_ylabel("normal force (N)")
    ax_b.set_title("(b) force tracking (dotted: stiffness switches)", fontsize=9)
    ax_b.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return fig


def table1_points(log: RunLog, printed_column: int) -> tuple[np.ndarray, np.ndarray]:
    """(t, w cm^2) of Table 1's printed indices (column 5: DLS, 9: DLS+SA), each at the run's
    sample nearest its printed position (Table 1 gives positions, not times)."""
    p = paper.TABLE1[:, :2] / CM
    k = np.array([int(np.argmin(np.hypot(*(log.x - row).T))) for row in p])
    return log.t[k], paper.TABLE1[:, printed_column]


def manipulability_figure(dls: RunLog, dls_sa: RunLog, title: str):
    """w over the run for DLS and DLS+SA, Table 1's printed indices as points (crack)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for log, color, column in ((dls, "tab:blue", 5), (dls_sa, "tab:green", 9)):
        ax.plot(log.t, log.manipulability * CM ** 2, color=color, lw=1.2, label=f"{log.ik.upper()}, this run")
        if log.scenario.name == "crack":
            t, w = table1_points(log, column)
            ax.plot(t, w, "o", color=color, ms=4, mfc="none", label=f"{log.ik.upper()}, Table 1 (printed)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("manipulability w (cm$^2$)")
    ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return fig


def arm_figure(log: RunLog, title: str, poses: int = 9):
    """The arm at `poses` instants evenly over the run (lighter earlier), over the surface."""
    plt = pyplot()
    arm = build_arm(log.scenario)
    fig, ax = plt.subplots(figsize=(6, 6.5))
    profile = surface_cm(log, margin_m=0.05)
    ax.fill_betweenx(profile[:, 1], profile[:, 0], profile[:, 0].max() + 3, color="0.88")
    ax.plot(profile[:, 0], profile[:, 1], "k-", lw=1.6, label="surface")
    ax.plot(log.x[:, 0] * CM, log.x[:, 1] * CM, color="tab:red", lw=1.0, label="tool path")
    for j, k in enumerate(np.linspace(0, len(log.t) - 1, poses).round().astype(int)):
        pts = arm.link_points(log.q[k]) * CM
        shade = 0.75 - 0.65 * j / max(poses - 1, 1)
        ax.plot(pts[:, 0], pts[:, 1], "-", color=str(shade), lw=2.0, label=f"t = {log.t[k]:.1f} s" if j in (0, poses - 1) else None)
        ax.plot(pts[:-1, 0], pts[:-1, 1], "o", color=str(shade), ms=5)
    ax.plot(0, 0, "ks", ms=8, label="base")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return fig


def write(fig, path: Path) -> Path:
    return save_figure(pyplot(), fig, path)
