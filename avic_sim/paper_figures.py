"""Figures like the paper's, in its units (cm, N, s; matplotlib, Agg backend):

- `tracking_figure`: the pair of panels of Figs. 6-10, (a) position tracking, the commanded point x_c and
  the tool x against the surface profile with its crack or burr, (b) force tracking, f_e against
  f_d along the surface normal with the stiffness switches marked; several runs overlaid
  (classical and AVIC: Figs. 6 and 7 as one comparison);
- `manipulability_figure`: the index w over the run for DLS and DLS+SA, with Table 1's printed indices
  as points at the run's sample nearest each printed position (crack only: Table 1's run);
- `schematic_figure`: Fig. 2, the arm's schematic from config/robot.yaml over the scenario's surface, and
  the run's arm at a few instants.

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


def arm_clear(arm, surface, q, samples: int = 60) -> bool:
    """True if no link of the arm at q is inside the material: links 1 to n-1 nowhere, the last
    link no deeper than the tool tip's own contact deflection (d = f_e / k_e at the tip)."""
    pts = arm.link_points(q)
    tip = max(surface.penetration(pts[-1]), 0.0)
    u = np.linspace(0.0, 1.0, samples)[:, None]
    for i, (a, b) in enumerate(zip(pts[:-1], pts[1:])):
        allowed = tip if i == arm.n - 1 else 0.0
        if max(surface.penetration(p) for p in a + u * (b - a)) > allowed + 1e-9:
            return False
    return True


def schematic_instants(log: RunLog, count: int = 3, step_s: float = 0.5) -> np.ndarray:
    """Sample indices of `count` instants spread over the run, chosen among those every `step_s`
    at which the arm is clear of the material (`arm_clear`: no link collision is modelled, so
    the run's arm may pass behind the wall line)."""
    arm, surface = build_arm(log.scenario), build_environment(log.scenario).surface
    every = max(int(round(step_s / log.scenario.period_s)), 1)
    clear = [k for k in range(0, len(log.t), every) if arm_clear(arm, surface, log.q[k])]
    if len(clear) <= count:
        return np.array(clear, dtype=int)
    return np.array([clear[i] for i in np.linspace(0, len(clear) - 1, count).round().astype(int)])


def clear_pose(arm, surface, p, samples: int = 720) -> np.ndarray | None:
    """The joint vector of largest manipulability over the self-motion that puts the tool at p
    with the arm clear of the material (`arm_clear`), the tool angle scanned at 2 pi / samples;
    None if there is none."""
    poses = [q for i in range(samples) for q in arm.self_motion(p, 2 * np.pi * i / samples)
             if arm_clear(arm, surface, q)]
    return np.array(max(poses, key=arm.manipulability)) if poses else None


MATERIAL_DEPTH_M = 0.05   # how far behind the surface Fig. 2 draws the material
MARGIN_M = 0.03           # how far beyond the path's ends it draws the surface
LABEL_BOX = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.85}
ZONE_SHADES = ("#c9b79c", "#ddd0bb", "#eee6d8", "#f6f1ea")   # one per stiffness interval, in order


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.hypot(*v)


def _angle_arc(ax, centre, start_rad, sweep_rad, radius, text):
    """A joint angle: an arc of `sweep_rad` from the direction `start_rad` with an arrow head at its
    end and its label just outside the arc's middle."""
    from matplotlib.patches import Arc
    a0, a1 = sorted((start_rad, start_rad + sweep_rad))
    ax.add_patch(Arc(centre, 2 * radius, 2 * radius, theta1=np.degrees(a0), theta2=np.degrees(a1),
                     color="tab:purple", lw=1.0, zorder=4))
    end = start_rad + sweep_rad
    head = centre + radius * np.array([np.cos(end), np.sin(end)])
    tangent = np.sign(sweep_rad) * np.array([-np.sin(end), np.cos(end)])
    ax.annotate("", head, head - 0.6 * tangent, arrowprops=dict(arrowstyle="-|>", color="tab:purple", lw=1.0))
    mid = start_rad + sweep_rad / 2
    ax.text(*(centre + 0.6 * radius * np.array([np.cos(mid), np.sin(mid)])), text, color="tab:purple",
            fontsize=10, ha="center", va="center", zorder=6)


def _clearance(point, segments) -> float:
    """The distance from point to the nearest of the segments ((a, b) pairs)."""
    best = np.inf
    for a, b in segments:
        ab = b - a
        u = np.clip((point - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
        best = min(best, float(np.hypot(*(point - a - u * ab))))
    return best


def _aligned(side) -> dict:
    """ha/va that put a text on the `side` (a unit vector) of its anchor point."""
    return {"ha": "left" if side[0] > 0.3 else "right" if side[0] < -0.3 else "center",
            "va": "bottom" if side[1] > 0.3 else "top" if side[1] < -0.3 else "center"}


def _frame(ax, origin, x_dir, length, names, label, avoid=(), inside=lambda p: False):
    """A frame: its x (red) and y (green) axes as arrows, their names, and the frame's label
    beyond the name of its y axis, or across from it: of the two not `inside`, the one farther
    from `avoid`."""
    x_dir = _unit(x_dir)
    y_dir = np.array([-x_dir[1], x_dir[0]])
    for d, color, name in ((x_dir, "tab:red", names[0]), (y_dir, "tab:green", names[1])):
        ax.annotate("", origin + length * d, origin, arrowprops=dict(arrowstyle="-|>", color=color, lw=1.4),
                    zorder=7)
        ax.text(*(origin + (length + 1.0) * d), name, color=color, fontsize=10, ha="center", va="center")
    side = max((y_dir, -y_dir), key=lambda v: (not inside(origin + (length + 3.0) * v),
                                               _clearance(origin + (length + 3.0) * v, avoid)))
    ax.text(*(origin + (length + 1.8) * side), label, fontsize=8.5, **_aligned(side))


def _annotated_arm(ax, arm, surface, q, name: str, avoid: list) -> None:
    """The arm at q as Fig. 2 draws it: links with their lengths L_i, centres of mass m_i, joint
    angles q_i (q1 from x0, q_i from the extension of link i-1), the wrist F/T sensor, the base
    and tool frames; each label on the side of its link farther from the `avoid` segments (cm)."""
    pts = arm.link_points(q) * CM
    ax.plot(pts[:, 0], pts[:, 1], "-", color="#34495e", lw=3.2, solid_capstyle="round", zorder=5, label=name)
    ax.plot(pts[:-1, 0], pts[:-1, 1], "o", color="white", mec="#34495e", mew=1.6, ms=8, zorder=6)
    com = arm.com_positions(q) * CM
    ax.plot(com[:, 0], com[:, 1], "o", color="white", mec="k", ms=7, zorder=7,
            label="centre of mass of link i ($m_i$, at $L_{ci}$ = $L_i$/2)")
    ax.plot(com[:, 0], com[:, 1], "+", color="k", ms=7, zorder=8)
    phi = np.cumsum(q)
    for i in range(arm.n):
        d = np.array([np.cos(phi[i]), np.sin(phi[i])])
        side = np.array([-d[1], d[0]])
        mid = 0.5 * (pts[i] + pts[i + 1])
        if _clearance(mid + 3.0 * side, avoid) < _clearance(mid - 3.0 * side, avoid):
            side = -side
        length, mass = f"$L_{i + 1}$ = {arm.lengths[i] * CM:.1f} cm", f"$m_{i + 1}$"
        if _clearance(com[i] - 2.0 * side, avoid) > 1.5:     # the mass across the link, else under L_i
            ax.text(*(com[i] - 0.9 * side), mass, fontsize=9, **_aligned(-side))
        else:
            length = f"{mass}\n{length}" if side[1] > 0.3 else f"{length}\n{mass}"
        ax.text(*(mid + 1.0 * side), length, fontsize=9, linespacing=1.5, **_aligned(side))
    _angle_arc(ax, pts[0], 0.0, q[0], 4.5, "$q_1$")
    for i in range(1, arm.n):
        ext = pts[i] + 4.5 * np.array([np.cos(phi[i - 1]), np.sin(phi[i - 1])])
        ax.plot([pts[i, 0], ext[0]], [pts[i, 1], ext[1]], ":", color="0.4", lw=0.9, zorder=4)
        _angle_arc(ax, pts[i], phi[i - 1], q[i], 4.0, f"$q_{i + 1}$")
    last = np.array([np.cos(phi[-1]), np.sin(phi[-1])])
    sensor = pts[-1] - 2.5 * last          # the F/T sensor at the wrist, just before the tool tip
    ax.plot(*sensor, marker=(4, 0, np.degrees(phi[-1]) + 45), color="tab:cyan", mec="k", ms=11, ls="none",
            zorder=8, label="F/T sensor (wrist)")
    _frame(ax, np.zeros(2), [1, 0], 5.0, ("$x_0$", "$y_0$"), "base frame {0}")
    _frame(ax, pts[-1], last, 3.5, ("$x_t$", "$y_t$"), "tool frame {t}", avoid + list(zip(pts[:-1], pts[1:])),
           inside=lambda p: surface.penetration(p / CM) > -0.01)
    ax.plot(0, 0, "ks", ms=9, zorder=8)


def schematic_figure(log: RunLog, title: str):
    """Fig. 2's schematic from config/robot.yaml and the run: links L1-L3 with their lengths,
    joint angles q1-q3, the base and tool frames, the centres of mass, the wrist F/T sensor, the
    surface with its inward normal and its stiffness zones (k_e of each interval of the schedule,
    where the commanded path runs then; the crack an empty groove, the burr a bump), the tool
    path, and the run's arm at a few labelled instants clear of the material (`schematic_instants`),
    the first one annotated (`_annotated_arm`); a run clear at no instant annotates `clear_pose`
    at its first tool point instead."""
    plt = pyplot()
    sc = log.scenario
    arm = build_arm(sc)
    env = build_environment(sc)
    surface, ctx = env.surface, metrics_context(sc)
    n, tangent = surface.normal, surface.tangent
    fig, ax = plt.subplots(figsize=(7.4, 9.6))

    # the run's arm at a few instants clear of the material, the first annotated; if it is clear at
    # none, the clear pose of largest w that reaches the run's first tool point is annotated instead
    ks = schematic_instants(log)
    q = log.q[ks[0]] if len(ks) else clear_pose(arm, surface, log.x[0])
    if len(ks):
        name = f"arm at t = {log.t[ks[0]]:.1f} s"
    elif q is not None:
        name = "arm reaching the run's first point (the run's arm is never clear)"
    else:   # a surface no pose reaching the path's start keeps clear of: the run's own first pose
        q, name = log.q[0], f"arm at t = {log.t[0]:.1f} s (inside the material: no pose reaching it is clear)"

    # the material: one band per stiffness interval, where the commanded path runs meanwhile
    s_start, s_end = (surface.coordinate(p) for p in (ctx.path_start, log.x_c[-1]))
    ahead = 1.0 if s_end >= s_start else -1.0
    switches = [t for t in ctx.switch_times if t < log.t[-1]]
    edges = ([s_start - ahead * MARGIN_M]
             + [surface.coordinate(ctx.path_start + ctx.path_velocity * t) for t in switches]
             + [s_end + ahead * MARGIN_M])
    times = [0.0, *switches, None]
    for i, (s_a, s_b) in enumerate(zip(edges[:-1], edges[1:])):
        s_a, s_b = sorted((s_a, s_b))
        back = [surface.origin + s * tangent + MATERIAL_DEPTH_M * n for s in (s_b, s_a)]
        band = np.vstack([surface.polyline(s_a, s_b), back]) * CM
        when = (f"t < {times[1]:g} s" if i == 0 and times[1] is not None else
                f"t > {times[i]:g} s" if times[i + 1] is None and i else
                "whole run" if times[i + 1] is None else f"{times[i]:g}-{times[i + 1]:g} s")
        ax.fill(band[:, 0], band[:, 1], color=ZONE_SHADES[i % len(ZONE_SHADES)], ec="none", zorder=1,
                label=f"material, $k_e$ = {sc.stiffness_values[i]:,.0f} N/m ({when})")
    s_lo, s_hi = min(edges), max(edges)
    profile = surface.polyline(s_lo, s_hi) * CM
    ax.plot(profile[:, 0], profile[:, 1], "k-", lw=1.6, label="surface", zorder=3)
    tool = arm.fk(q)     # the normal at the end of the drawn surface farther from the annotated tool
    s_foot = max((s_lo + 0.01, s_hi - 0.01), key=lambda s: abs(s - surface.coordinate(tool)))
    foot = (surface.origin + s_foot * tangent) * CM
    ax.annotate("", foot + 3.5 * n, foot, arrowprops=dict(arrowstyle="-|>", color="k", lw=1.2), zorder=7)
    ax.text(*(foot + 1.75 * n + 1.0 * tangent), "$n$", fontsize=10, ha="center", va="center")
    if surface.step:     # the feature named in the material behind it, where no arm is drawn
        s_mid = 0.5 * (surface.s_start + surface.s_end)
        level = max(surface.step, 0.0) + 0.5 * (MATERIAL_DEPTH_M - max(surface.step, 0.0))
        ax.text(*((surface.origin + s_mid * tangent + level * n) * CM), sc.surface["profile"], fontsize=8.5,
                ha="center", va="center", rotation=90 - (90 - np.degrees(np.arctan2(tangent[1], tangent[0]))) % 180)

    ax.plot(log.x[:, 0] * CM, log.x[:, 1] * CM, color="tab:orange", lw=1.0, ls="--", label="tool path", zorder=3)

    main = arm.link_points(q) * CM
    away = -n       # out of the material
    others = []     # what the annotated arm's labels keep clear of
    for k in ks[1:]:
        pts = arm.link_points(log.q[k]) * CM
        others += list(zip(pts[:-1], pts[1:]))
        ax.plot(pts[:, 0], pts[:, 1], "-", color="0.68", lw=2.0, solid_capstyle="round", zorder=4,
                label="arm at later instants" if k == ks[1] else None)
        ax.plot(pts[:-1, 0], pts[:-1, 1], "o", color="0.68", ms=5, zorder=4)
        side = max((0.7 * away + 0.7 * tangent, 0.7 * away - 0.7 * tangent),
                   key=lambda v: _clearance(pts[-1] + 3.0 * v, list(zip(main[:-1], main[1:]))))
        ax.text(*(pts[-1] + 0.8 * side), f"t = {log.t[k]:.1f} s", fontsize=8, color="0.3",
                bbox=LABEL_BOX, zorder=9, **_aligned(side))
    if len(ks):
        ax.text(*(main[-1] + 0.8 * away - 0.8 * tangent), f"t = {log.t[ks[0]]:.1f} s", fontsize=8,
                bbox=LABEL_BOX, **_aligned(0.7 * away - 0.7 * tangent))
    _annotated_arm(ax, arm, surface, q, name, others + list(zip(profile[:-1], profile[1:])))

    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, frameon=False)
    fig.suptitle(title, fontsize=10)
    for _ in range(2):   # the figure as tall as the drawing, every label inside the axes
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        fig.set_size_inches(7.4, float(np.clip(6.4 * (y1 - y0) / (x1 - x0) + 2.4, 5.5, 11.0)))
        _fit_texts(fig, ax)
    return fig


def _fit_texts(fig, ax, pad_cm: float = 0.8) -> None:
    """Widen the axes' limits to hold every text of the axes (at the figure's present size)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    to_data = ax.transData.inverted()
    corners = [to_data.transform(t.get_window_extent(renderer).get_points()) for t in ax.texts if t.get_text().strip()]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    for (a0, b0), (a1, b1) in corners:
        x0, x1, y0, y1 = min(x0, a0 - pad_cm), max(x1, a1 + pad_cm), min(y0, b0 - pad_cm), max(y1, b1 + pad_cm)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)


def write(fig, path: Path) -> Path:
    return save_figure(pyplot(), fig, path)
