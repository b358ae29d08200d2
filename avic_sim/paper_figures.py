"""Figures like the paper's (matplotlib, Agg backend; positions in mm along the surface normal,
forces in N, times in s):

- `run_figure`: Figs. 6-10 for one run, (a) position tracking against time, the tool x and the
  commanded point x_c along the surface normal n with the surface under the tool (so the
  penetration f_d / k_e shows its steps), (b) force tracking, f_e against f_d, the stiffness
  switches marked; on a surface with a crack or a burr each panel has a boxed inset of the run
  after the feature, leaving out the edge spikes (Fig. 9's boxed graph). `figure_name` gives
  its file name under the paper's number (`fig7_flat_avic.png`);
- `comparison_figure`: several runs of one scenario (classical and AVIC), position, force and
  force error against time, each run in a line style of its own that stays visible where the
  curves meet, and below them one zoomed panel around each stiffness switch;
- `manipulability_figure`: the index w over the run for DLS and DLS+SA, with Table 1's printed indices
  as points at the run's sample nearest each printed position (crack only: Table 1's run);
- `schematic_figure`: Fig. 2, the arm's schematic from config/robot.yaml over the scenario's surface, and
  the run's arm at a few instants.

Each `*_figure` returns the matplotlib Figure (tests read its lines back); `write` saves it.
"""
from __future__ import annotations

import numpy as np

from avic_control.scenario import build_arm, build_environment
from avic_sim import paper
from avic_sim.figures import method_name, pyplot, write
from avic_sim.run_log import RunLog
from avic_sim.simulator import metrics_context

CM = 100.0
MM = 1000.0
LEAD_S = 0.1
"""How long before a stiffness switch its zoomed panel starts (s)."""
SETTLED_N = 1.0
"""The force error under which the run is taken to have settled after a crack or burr (N)."""
STYLES = ({"color": "tab:red", "lw": 3.0, "alpha": 0.45, "ls": "-"},
          {"color": "tab:blue", "lw": 1.2, "ls": (0, (4, 2))},
          {"color": "tab:green", "lw": 1.0, "ls": ":"})
"""Line styles of the runs a comparison overlays: a wide pale solid line under a thin dashed
one, so that both show where the curves coincide."""


def surface_cm(log: RunLog, margin_m: float = 0.02) -> np.ndarray:
    """The surface profile under the run's tool path (cm): its tangential extent plus a margin."""
    surface = build_environment(log.scenario).surface
    s = [surface.coordinate(p) for p in (log.x[0], log.x[-1], log.x_c[0], log.x_c[-1])]
    return surface.polyline(min(s) - margin_m, max(s) + margin_m) * CM


def normal_forces(log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """(f_e, f_d) along the surface normal (N): the force the tool exerts, and the desired one."""
    n = metrics_context(log.scenario).normal
    return -log.wrench[:, :2] @ n, log.f_d @ n


def normal_positions(log: RunLog) -> dict:
    """Positions along the surface's inward normal n from its origin (mm, > 0 into the
    material), at each step: 'surface' under the tool (the crack's bottom, the burr's top),
    'x' the tool, 'x_c' the commanded point."""
    surface = build_environment(log.scenario).surface
    step = np.array([surface.offset(s) for s in (log.x - surface.origin) @ surface.tangent])
    return {"surface": step * MM, "x": (log.x - surface.origin) @ surface.normal * MM,
            "x_c": (log.x_c - surface.origin) @ surface.normal * MM}


def feature_end_s(log: RunLog) -> float | None:
    """When the tool last leaves the crack or burr (s), None on a surface without one or if
    the run never reaches it."""
    inside = normal_positions(log)["surface"] != 0.0
    return float(log.t[np.nonzero(inside)[0][-1]]) if inside.any() else None


def label(log: RunLog) -> str:
    """The run's controller and IK as the figures name them ('AVIC + DLS+SA')."""
    return f"{method_name(log.controller)} + {method_name(log.ik)}"


def figure_name(log: RunLog) -> str:
    """The run's file name under the paper's figure number (`fig9_crack_avic.png`), or without
    one for a scenario and controller the paper draws no figure of (`crack_classical.png`)."""
    number = paper.FIGURES.get((log.scenario.name, log.controller))
    stem = f"{log.scenario.name}_{log.controller}"
    return f"fig{number}_{stem}.png" if number else f"{stem}.png"


def figure_title(log: RunLog) -> str:
    """The run's figure title: the paper's number where it has one ('Fig. 7, flat: AVIC + DLS')."""
    number = paper.FIGURES.get((log.scenario.name, log.controller))
    return f"{f'Fig. {number}, ' if number else ''}{log.scenario.name}: {label(log)}"


def switches(log: RunLog) -> list:
    """(t, k_e before, k_e after) of each stiffness switch within the run."""
    st = log.scenario.stiffness
    return [(ts, a, b) for ts, a, b in zip(st.times_s[1:], st.k_e, st.k_e[1:]) if ts <= log.t[-1]]


def _mark_switches(ax, log: RunLog) -> None:
    """A dotted line at each stiffness switch."""
    for k, (ts, _, _) in enumerate(switches(log)):
        ax.axvline(ts, color="0.45", lw=0.9, ls=":", label="stiffness switch" if k == 0 else None)


def _name_switches(ax, log: RunLog) -> None:
    """k_e before and after each stiffness switch, at the top of ax."""
    for ts, a, b in switches(log):
        ax.annotate(f"$k_e$ {a:g} → {b:g} N/m", (ts, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -3), textcoords="offset points", ha="left", va="top", fontsize=7, color="0.3")


def _y_range(ax, t0: float = -np.inf, t1: float = np.inf, margin: float = 0.15) -> tuple[float, float]:
    """The range of ax's curves (not its axvlines and axhlines) over t0..t1, plus a margin; a
    sample a recording lacks (NaN: a run stopped before its last step's observers) is no part of it."""
    ys = []
    for line in ax.get_lines():
        t, y = np.asarray(line.get_xdata(), dtype=float), np.asarray(line.get_ydata(), dtype=float)
        if t.size > 2:
            ys.append(y[(t >= t0) & (t <= t1) & np.isfinite(y)])
    ys = np.concatenate(ys)
    lo, hi = float(ys.min()), float(ys.max())
    pad = max(hi - lo, 0.1) * margin
    return lo - pad, hi + pad


def _fit(ax, t0: float, t1: float) -> None:
    """x-range t0..t1, y-range ax's curves over it."""
    ax.set_xlim(t0, t1)
    ax.set_ylim(*_y_range(ax, t0, t1))


def quiet_start_s(log: RunLog) -> float | None:
    """After a crack or burr: when the edges' transients are over (s), LEAD_S after the last
    sample with |f_e - f_d| > SETTLED_N between the tool leaving the feature and the next
    stiffness switch (at most LEAD_S before that switch). None without a feature, or if the
    run ends first."""
    end = feature_end_s(log)
    if end is None:
        return None
    later = [ts for ts, _, _ in switches(log) if ts > end]
    until = later[0] if later else float(log.t[-1])
    f_e, f_d = normal_forces(log)
    loud = (log.t > end) & (log.t < until) & (np.abs(f_e - f_d) > SETTLED_N)
    start = min(float(log.t[loud][-1]) if loud.any() else end, until - 2 * LEAD_S) + LEAD_S
    return start if end < start < log.t[-1] - LEAD_S else None


def _boxed_inset(ax, draw, logs: list[RunLog], squash: float = 4.0):
    """After a crack or burr: an inset of ax drawn by draw(inset), from the latest
    quiet_start_s of the logs to the end, its y-range the data there (so the edge spikes are
    left out), the zoomed region boxed in ax (Fig. 9's boxed graph; ax's x-range is to be the
    run's). Drawn only where the spikes squash that data, ax's y-range over squash times the
    inset's: over the zoomed times (at least the right 28 % of ax, at most the right 58 %),
    above or below that data, where there is more room. None where not drawn."""
    starts = [quiet_start_s(log) for log in logs]
    if None in starts:
        return None
    log, start = logs[0], max(starts)
    y0, y1 = ax.get_ylim()
    probe = ax.inset_axes((0, 0, 0, 0))
    draw(probe)
    lo, hi = _y_range(probe, start, float(log.t[-1]))
    probe.remove()
    if (y1 - y0) < squash * (hi - lo):
        return None
    below, above = (lo - y0) / (y1 - y0), (y1 - hi) / (y1 - y0)
    bottom, top = (hi - y0) / (y1 - y0) + 0.05, 0.8
    if below > above:
        bottom, top = 0.08, (lo - y0) / (y1 - y0) - 0.05
    left = min(max((start - log.t[0]) / (log.t[-1] - log.t[0]), 0.42), 0.7)
    inset = ax.inset_axes((left, bottom, 0.98 - left, max(top - bottom, 0.3)))
    draw(inset)
    _fit(inset, start, float(log.t[-1]))
    inset.tick_params(labelsize=7)
    inset.set_title(f"after the {log.scenario.surface['profile']}", fontsize=7, pad=2)
    ax.indicate_inset_zoom(inset, edgecolor="0.3")
    return inset


def _material(ax, t, surface) -> None:
    """The material beyond the surface under the tool, shaded (the y-range is set after)."""
    ax.fill_between(t, surface, surface.max() + 100.0, color="0.93", lw=0, label="material")


def _position_lines(ax, log: RunLog) -> None:
    p = normal_positions(log)
    _material(ax, log.t, p["surface"])
    ax.plot(log.t, p["surface"], "k-", lw=1.4, label="surface")
    ax.plot(log.t, p["x_c"], color="tab:orange", lw=1.0, ls=(0, (4, 2)), label="commanded $x_c$")
    ax.plot(log.t, p["x"], color="tab:blue", lw=1.2, label="tool $x$")
    _mark_switches(ax, log)


def _force_lines(ax, log: RunLog) -> None:
    f_e, f_d = normal_forces(log)
    ax.plot(log.t, f_d, "k--", lw=1.0, label="desired $f_d$")
    ax.plot(log.t, f_e, color="tab:blue", lw=1.1, label="exerted $f_e$")
    _mark_switches(ax, log)


LEGEND = {"fontsize": 7, "loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}
"""A legend beside its panel, on the right, where it hides no curve."""
POSITION_LABEL = "position along $n$ (mm)"
FORCE_LABEL = "force along $n$ (N)"
ERROR_LABEL = "force error $f_e - f_d$ (N)"


def run_figure(log: RunLog, title: str):
    """Figs. 6-10 for one run: (a) position and (b) force tracking against time, stacked on one
    time axis; a boxed inset in each after a crack or burr."""
    plt = pyplot()
    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(10.0, 7.0), sharex=True)
    _position_lines(ax_a, log)
    ax_a.set_ylim(*_y_range(ax_a, margin=0.08))
    ax_a.set_ylabel(POSITION_LABEL)
    ax_a.set_title("(a) position tracking ($n$: the surface normal, into the material)", fontsize=9)
    _boxed_inset(ax_a, lambda ax: _position_lines(ax, log), [log])
    _force_lines(ax_b, log)
    _name_switches(ax_b, log)
    ax_b.set_ylabel(FORCE_LABEL)
    ax_b.set_xlabel("t (s)")
    ax_b.set_title("(b) force tracking", fontsize=9)
    _boxed_inset(ax_b, lambda ax: _force_lines(ax, log), [log])
    for ax in (ax_a, ax_b):
        ax.set_xlim(log.t[0], log.t[-1])
        ax.tick_params(labelbottom=ax is ax_b)
        ax.legend(**LEGEND)
    fig.suptitle(title, fontsize=10)
    return fig


def comparison_figure(logs: list[RunLog], title: str, names: list[str] | None = None):
    """Runs of one scenario overlaid (STYLES: the first wide and pale, the next thin and dashed):
    (a) the tool along the surface normal with the surface, (b) f_e with f_d, (c) f_e - f_d,
    against time; (d) one panel per stiffness switch, f_e - f_d from LEAD_S before it to the end
    of the overshoot metric's window (avic_sim.metrics), its range boxed in (c); after a crack or
    burr boxed insets in (a) and (b) leave out the edge spikes. names: each run's legend entry
    (default: its controller + IK)."""
    plt = pyplot()
    first = logs[0]
    names = [label(log) for log in logs] if names is None else names
    ctx = metrics_context(first.scenario)
    sw = switches(first)
    fig = plt.figure(figsize=(10.5, 10.0 if sw else 7.5), layout="constrained")
    main, below = fig.subfigures(2, 1, height_ratios=[3, 1]) if sw else (fig, None)
    ax_a, ax_b, ax_c = main.subplots(3, 1, sharex=True)
    zooms = np.atleast_1d(below.subplots(1, len(sw))) if sw else []

    def positions(ax):
        p = normal_positions(first)
        _material(ax, first.t, p["surface"])
        ax.plot(first.t, p["surface"], "k-", lw=1.4, label="surface")
        for log, style, name in zip(logs, STYLES, names):
            ax.plot(log.t, normal_positions(log)["x"], **style, label=f"tool $x$, {name}")
        _mark_switches(ax, first)

    def forces(ax):
        ax.plot(first.t, normal_forces(first)[1], "k--", lw=0.9, label="desired $f_d$")
        for log, style, name in zip(logs, STYLES, names):
            ax.plot(log.t, normal_forces(log)[0], **style, label=f"$f_e$, {name}")
        _mark_switches(ax, first)

    def errors(ax):
        ax.axhline(0.0, color="k", lw=0.6)
        for log, style, name in zip(logs, STYLES, names):
            f_e, f_d = normal_forces(log)
            ax.plot(log.t, f_e - f_d, **style, label=name)
        _mark_switches(ax, first)

    positions(ax_a)
    ax_a.set_ylim(*_y_range(ax_a, margin=0.08))
    ax_a.set_ylabel(POSITION_LABEL)
    ax_a.set_title("(a) position tracking ($n$: the surface normal, into the material)", fontsize=9)
    _boxed_inset(ax_a, positions, logs)
    forces(ax_b)
    _name_switches(ax_b, first)
    ax_b.set_ylabel(FORCE_LABEL)
    ax_b.set_title("(b) force tracking", fontsize=9)
    _boxed_inset(ax_b, forces, logs)
    errors(ax_c)
    ax_c.set_ylabel(ERROR_LABEL)
    ax_c.set_xlabel("t (s)")
    ax_c.set_title("(c) force error" + (" (boxed: the panels below)" if sw else ""), fontsize=9)
    for ax in (ax_a, ax_b, ax_c):
        ax.set_xlim(first.t[0], first.t[-1])
        ax.legend(**LEGEND)
    for k, (ax, (ts, a, b)) in enumerate(zip(zooms, sw)):
        errors(ax)
        ramp = ctx.transition_times[k] if k < len(ctx.transition_times) else 0.0
        _fit(ax, ts - LEAD_S, min(ts + ramp + ctx.overshoot_window_s, float(first.t[-1])))
        ax.set_title(f"({chr(ord('d') + k)}) at t = {ts:g} s: $k_e$ {a:g} → {b:g} N/m", fontsize=8)
        ax.set_xlabel("t (s)")
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.set_ylabel(ERROR_LABEL, fontsize=8)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        ax_c.indicate_inset((x0, y0, x1 - x0, y1 - y0), edgecolor="0.3")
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
        ax.plot(log.t, log.manipulability * CM ** 2, color=color, lw=1.2, label=f"{method_name(log.ik)}, this run")
        if log.scenario.name == "crack":
            t, w = table1_points(log, column)
            ax.plot(t, w, "o", color=color, ms=4, mfc="none", label=f"{method_name(log.ik)}, Table 1 (printed)")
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

