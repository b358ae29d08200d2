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
    """Lay out, write (110 dpi, the directory made if needed) and close a figure."""
    path = Path(path)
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
    paper's figure of the run and the arm: avic_sim.paper_figures).

    `series` holds arrays t, x (N,2), x_ref (N,2), f_n (N,), f_d_n (N,), manipulability (N,),
    psi (N,2) (may be absent for classical).
    """
    plt = pyplot()
    out_dir = Path(out_dir)
    t = series["t"]
    written = []

    def mark(ax):
        for ts in switch_times:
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


SWEEP_METRICS = ("force.rms_error_N", "force.overshoot_N", "position.rms_error_m", "manipulability.mean",
                 "contact_lost_fraction")
"""What a sweep figure shows (force.overshoot_N: the largest over the stiffness changes)."""


def _sweep_value(row: dict, metric: str) -> float:
    if metric == "force.overshoot_N":
        values = [v for k, v in row.items() if k.startswith("force.overshoot_N.") and v is not None]
        return max(values) if values else float("nan")
    value = row.get(metric)
    return float("nan") if value is None else float(value)


def sweep_figures(rows: list, axes: list, out_dir: Path) -> list:
    """Each metric over one axis (line plots, one PNG) or two (a heatmap per metric); points
    gamma-unstable by stability.check_gamma are marked x, failed ones are blank. None for more
    axes. axes: (key, values) in grid order."""
    if not 1 <= len(axes) <= 2:
        return []
    plt = pyplot()
    out_dir = Path(out_dir)
    by_point = {tuple(repr(r.get(key)) for key, _ in axes): r for r in rows}
    labels = [[f"{v:.4g}" if isinstance(v, float) else str(v) for v in values] for _, values in axes]
    written = []
    if len(axes) == 1:
        (key, values), = axes
        fig, axs = plt.subplots(len(SWEEP_METRICS), 1, figsize=(6.5, 1.9 * len(SWEEP_METRICS)), sharex=True)
        x = np.arange(len(values))
        for ax, metric in zip(axs, SWEEP_METRICS):
            cells = [by_point.get((repr(v),), {}) for v in values]
            y = np.array([_sweep_value(c, metric) if c.get("status") == "ok" else np.nan for c in cells])
            ax.plot(x, y, "o-", ms=3, lw=1.0)
            bad = [i for i, c in enumerate(cells) if c.get("stable") is False]
            ax.plot(x[bad], y[bad], "x", color="tab:red", ms=7, label="gamma unstable (eq. 51 loop check)")
            ax.set_ylabel(metric, fontsize=7)
            if bad:
                ax.legend(fontsize=7)
        axs[-1].set_xticks(x, labels[0], rotation=60, fontsize=7)
        axs[-1].set_xlabel(key)
        return [save_figure(plt, fig, out_dir / "sweep.png")]
    (key0, values0), (key1, values1) = axes
    for metric in SWEEP_METRICS:
        grid = np.full((len(values0), len(values1)), np.nan)
        unstable = []
        for i, v0 in enumerate(values0):
            for j, v1 in enumerate(values1):
                cell = by_point.get((repr(v0), repr(v1)), {})
                if cell.get("status") == "ok":
                    grid[i, j] = _sweep_value(cell, metric)
                if cell.get("stable") is False:
                    unstable.append((j, i))
        fig, ax = plt.subplots(figsize=(6.5, 5))
        image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        fig.colorbar(image, ax=ax, label=metric)
        if unstable:
            ax.plot(*zip(*unstable), "x", color="tab:red", ms=6, label="gamma unstable (loop check)")
            ax.legend(fontsize=7, loc="upper right")
        ax.set_xticks(range(len(values1)), labels[1], rotation=60, fontsize=7)
        ax.set_yticks(range(len(values0)), labels[0], fontsize=7)
        ax.set_xlabel(key1)
        ax.set_ylabel(key0)
        written.append(save_figure(plt, fig, out_dir / f"sweep_{metric.replace('.', '_')}.png"))
    return written


MAP_STYLE = {"settled": ("o", "tab:green"), "ringing": ("s", "tab:orange"), "contact lost": ("X", "tab:red")}


def stability_map_figure(result: dict, out_path: Path, title: str) -> Path:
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
    ax.set_xlabel("B (N s/m)")
    ax.set_ylabel("gamma")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return save_figure(plt, fig, out_path)
