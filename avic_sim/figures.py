"""PNG figures of a run (position, force, force error, manipulability, psi), of a sweep and
of the stability map (matplotlib, Agg backend). The paper's own figures: avic_sim.paper_figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np


METHOD_NAMES = {"classical": "classical", "avic": "AVIC", "dls": "DLS", "dls-sa": "DLS+SA"}
"""How a figure names each controller and IK method."""


def method_name(method: str) -> str:
    """A controller's or IK method's name in a figure ('dls-sa': DLS+SA)."""
    return METHOD_NAMES.get(method, method)


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(plt, fig, path) -> Path:
    """Lay out (tight, unless the figure has a layout of its own), write (110 dpi, the directory
    made if needed) and close a figure."""
    path = Path(path)
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(fig, path) -> Path:
    """save_figure with pyplot: a `*_figure`'s Figure to path."""
    return save_figure(pyplot(), fig, path)


def write_figures(series: dict, out_dir: Path, title: str, switch_times=()) -> list:
    """Write position, force, force error, manipulability and psi figures; return the paths (the
    paper's figure of the run and Fig. 2's schematic: avic_sim.paper_figures).

    `series` holds arrays t, x (N,2), x_ref (N,2), f_n (N,), f_d_n (N,), manipulability (N,),
    psi (N,2) (may be absent for classical).
    """
    plt = pyplot()
    out_dir = Path(out_dir)
    t = series["t"]
    written = []

    def mark(ax):   # the switches within the run (one stopped early has none after its end)
        for ts in switch_times:
            if len(t) and ts <= t[-1]:
                ax.axvline(ts, color="0.6", lw=0.8, ls=":")

    def save(fig, name):
        fig.suptitle(title, fontsize=10)
        written.append(save_figure(plt, fig, out_dir / name))

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, (ax, lab) in enumerate(zip(axes, ("x", "y"))):
        ax.plot(t, series["x_ref"][:, i] * 100, "k--", lw=1, label="surface point x_e(t)")
        ax.plot(t, series["x"][:, i] * 100, lw=1.2, label="tool")
        ax.set_ylabel(f"{lab} (cm)")
        mark(ax)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t (s)")
    save(fig, "position.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, series["f_d_n"], "k--", lw=1, label="f_d")
    ax.plot(t, series["f_n"], lw=1.2, label="f_e (normal)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("force (N)")
    mark(ax)
    ax.legend(fontsize=8)
    save(fig, "force.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, series["f_n"] - series["f_d_n"], lw=1.0)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("force error f_e - f_d (N)")
    mark(ax)
    save(fig, "force_error.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, series["manipulability"] * 1e4, lw=1.2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("manipulability w (cm$^2$)")
    save(fig, "manipulability.png")

    if series.get("psi") is not None:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(t, series["psi"][:, 0], lw=1.0, label="psi_x")
        ax.plot(t, series["psi"][:, 1], lw=1.0, label="psi_y")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("psi (m/s)")
        mark(ax)
        ax.legend(fontsize=8)
        save(fig, "psi.png")

    return written


QUANTITIES = {
    # scenario keys a sweep runs over (avic_control/scenario.py)
    "avic.gamma": ("update rate", "γ", "", 1.0),
    "avic.B": ("damping", "B", "N s/m", 1.0),
    "avic.M": ("inertia", "M", "kg", 1.0),
    "avic.K_free": ("free-space stiffness", "$K_{free}$", "N/m", 1.0),
    "avic.delta_x_e_m": ("surface over-estimate", "$δx_e$", "mm", 1e3),
    "classical.B": ("damping", "B", "N s/m", 1.0),
    "classical.K": ("stiffness", "K", "N/m", 1.0),
    "classical.M": ("inertia", "M", "kg", 1.0),
    "stiffness.transition_s": ("transition time", "", "s", 1.0),
    "force.desired_N": ("desired force", "$f_d$", "N", 1.0),
    "force.contact_threshold_N": ("contact threshold", "", "N", 1.0),
    "sensor.noise_std_N": ("sensor noise", "σ", "N", 1.0),
    "sensor.cutoff_hz": ("sensor cut-off", "$f_c$", "Hz", 1.0),
    "ik.k1": ("null-space gain", "$k_1$", "", 1.0),
    "ik.kappa_m": ("singular region", "κ", "mm", 1e3),
    "ik.lambda_max_m": ("maximum damping", "$λ_{max}$", "mm", 1e3),
    "control_period_s": ("sampling period", "ξ", "ms", 1e3),
    # metrics (avic_sim/metrics.py)
    "force.rms_error_N": ("rms force error", "", "N", 1.0),
    "force.overshoot_N": ("peak force error at a switch", "", "N", 1.0),
    "position.rms_error_m": ("rms position error", "", "mm", 1e3),
    "manipulability.mean": ("mean manipulability", "w", "cm²", 1e4),
    "contact_lost_fraction": ("contact lost", "", "% of the run", 1e2),
}
"""How a figure names a scenario key or a metric: key -> (name, symbol, unit, scale), the
value in SI units times scale being in unit. A key not here is shown as it is."""


def quantity_label(key: str) -> str:
    """An axis label for a scenario key or metric: 'damping B (N s/m)', 'update rate γ'."""
    name, symbol, unit, _ = QUANTITIES.get(key, (key, "", "", 1.0))
    return " ".join(part for part in (name, symbol, f"({unit})" if unit else "") if part)


def quantity_scale(key: str) -> float:
    """What a value of key in SI units is multiplied by to be in its label's unit."""
    return QUANTITIES.get(key, (key, "", "", 1.0))[3]


def _ticks(key: str, values) -> list:
    """Tick labels of the values of key, in its label's unit."""
    scale = quantity_scale(key)
    return [f"{v * scale:.4g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v) for v in values]


def _rotation(labels: list, width_chars: int = 70) -> int:
    """0, or 30 degrees where the labels side by side would be wider than width_chars."""
    return 0 if sum(len(text) + 2 for text in labels) <= width_chars else 30


SWEEP_METRICS = ("force.rms_error_N", "force.overshoot_N", "position.rms_error_m", "manipulability.mean",
                 "contact_lost_fraction")
"""What a sweep figure shows (force.overshoot_N: the largest over the stiffness changes)."""


def _sweep_value(row: dict, metric: str) -> float:
    if metric == "force.overshoot_N":
        values = [v for k, v in row.items() if k.startswith("force.overshoot_N.") and v is not None]
        return max(values) if values else float("nan")
    value = row.get(metric)
    return float("nan") if value is None else float(value)


def _cells(rows: list, axes: list) -> dict:
    return {tuple(repr(r.get(key)) for key, _ in axes): r for r in rows}


UNSTABLE_LABEL = "γ unstable (loop check)"


def sweep_line_figure(rows: list, key: str, values, title: str):
    """Each metric over one axis, one panel each; gamma-unstable points marked x, failed ones
    left out."""
    plt = pyplot()
    by_point = _cells(rows, [(key, values)])
    fig, axs = plt.subplots(len(SWEEP_METRICS), 1, figsize=(7.0, 2.0 * len(SWEEP_METRICS)), sharex=True)
    x = np.arange(len(values))
    for ax, metric in zip(axs, SWEEP_METRICS):
        cells = [by_point.get((repr(v),), {}) for v in values]
        y = np.array([_sweep_value(c, metric) if c.get("status") == "ok" else np.nan for c in cells])
        y = y * quantity_scale(metric)
        ax.plot(x, y, "o-", ms=3, lw=1.0)
        bad = [i for i, c in enumerate(cells) if c.get("stable") is False]
        ax.plot(x[bad], y[bad], "x", color="tab:red", ms=7, label=UNSTABLE_LABEL)
        ax.set_ylabel(quantity_label(metric), fontsize=8)
        ax.tick_params(labelsize=8)
        if bad and ax is axs[0]:
            ax.legend(fontsize=7)
    ticks = _ticks(key, values)
    axs[-1].set_xticks(x, ticks, rotation=_rotation(ticks))
    axs[-1].set_xlabel(quantity_label(key))
    fig.suptitle(title, fontsize=10)
    return fig


def sweep_heatmap_figure(rows: list, axes: list, metric: str, title: str):
    """One metric over two axes (rows: the first axis, columns: the second); gamma-unstable
    points marked x, failed ones blank."""
    plt = pyplot()
    by_point = _cells(rows, axes)
    (key0, values0), (key1, values1) = axes
    grid = np.full((len(values0), len(values1)), np.nan)
    unstable = []
    for i, v0 in enumerate(values0):
        for j, v1 in enumerate(values1):
            cell = by_point.get((repr(v0), repr(v1)), {})
            if cell.get("status") == "ok":
                grid[i, j] = _sweep_value(cell, metric) * quantity_scale(metric)
            if cell.get("stable") is False:
                unstable.append((j, i))
    fig, ax = plt.subplots(figsize=(7.0, 5.0))
    image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    fig.colorbar(image, ax=ax, label=quantity_label(metric))
    if unstable:
        ax.plot(*zip(*unstable), "x", color="tab:red", ms=6, label=UNSTABLE_LABEL)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    ticks0, ticks1 = _ticks(key0, values0), _ticks(key1, values1)
    ax.set_xticks(range(len(values1)), ticks1, rotation=_rotation(ticks1))
    ax.set_yticks(range(len(values0)), ticks0)
    ax.set_xlabel(quantity_label(key1))
    ax.set_ylabel(quantity_label(key0))
    ax.set_title(title, fontsize=10)
    return fig


def sweep_figures(rows: list, axes: list, out_dir: Path, scenario: str) -> list:
    """Each metric over one axis (sweep_line_figure, one PNG) or two (sweep_heatmap_figure, a PNG
    per metric); nothing for more axes. axes: (key, values) in grid order; scenario: the swept
    scenario's name, for the titles."""
    if not 1 <= len(axes) <= 2:
        return []
    plt = pyplot()
    out_dir = Path(out_dir)
    over = " and ".join(quantity_label(key) for key, _ in axes)
    if len(axes) == 1:
        (key, values), = axes
        fig = sweep_line_figure(rows, key, values, f"{scenario}: the metrics over {over}")
        return [save_figure(plt, fig, out_dir / "sweep.png")]
    titles = {metric: f"{scenario}: {quantity_label(metric)} over {over}" for metric in SWEEP_METRICS}
    return [save_figure(plt, sweep_heatmap_figure(rows, axes, metric, titles[metric]),
                        out_dir / f"sweep_{metric.replace('.', '_')}.png") for metric in SWEEP_METRICS]


MAP_STYLE = {"settled": ("o", "tab:green"), "ringing": ("s", "tab:orange"), "contact lost": ("X", "tab:red")}


def stability_map_figure(result: dict, title: str):
    """avic stability --map: each point's measured outcome over (B, gamma), with eq. 51's bound and
    the implemented loop's linear limit as curves over B (result: stability_map.stability_map)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 4.8))
    for label, (marker, color) in MAP_STYLE.items():
        points = [(b, g) for (g, b), c in result["outcome"].items() if c == label]
        if points:
            ax.scatter(*zip(*points), marker=marker, color=color, s=36, label=label, zorder=3)
    bs = result["bs"]
    ax.plot(bs, [result["bounds"][b]["paper_eq51"] for b in bs], "k--", lw=1.2, label="paper, eq. 51")
    ax.plot(bs, [result["bounds"][b]["loop"] for b in bs], "k-", lw=1.2, label="implemented loop, linear limit")
    ax.set_xlabel(quantity_label("avic.B"))
    ax.set_ylabel(quantity_label("avic.gamma"))
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig
