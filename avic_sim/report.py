"""What `avic sim --out DIR` writes (metrics.json and the figures of a run) and what
`avic compare --plot DIR` writes (the paper's figures of the comparison and report.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from avic_sim import strict_json
from avic_sim import paper_figures
from avic_sim.figures import write_figures
from avic_sim.paper_figures import normal_forces
from avic_sim.recording.batch import write_run_mcap
from avic_sim.run_log import RunLog
from avic_sim.simulator import metrics_context

SCHEMATIC = "fig2_schematic.png"   # Fig. 2: paper_figures.schematic_figure


def figure_series(log: RunLog) -> dict:
    """The arrays write_figures() plots, from a run."""
    ctx = metrics_context(log.scenario)
    f_n, f_d_n = normal_forces(log)
    return {
        "t": log.t,
        "x": log.x,
        "x_ref": ctx.path_start + np.outer(log.t, ctx.path_velocity),
        "f_n": f_n,
        "f_d_n": f_d_n,
        "manipulability": log.manipulability,
        "psi": log.psi if log.controller == "avic" else None,
    }


def write_run(log: RunLog, metrics: dict, out_dir: Path, mcap: bool = True) -> list:
    """metrics.json, the figures and (mcap) run.mcap: the run's topics as the ROS graph carries
    them (avic_sim.recording.batch.write_run_mcap), which `avic analyze` reads back."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(strict_json.dumps(metrics) + "\n")
    sc = log.scenario
    title = f"{sc.name}: {paper_figures.label(log)}"
    written = [out_dir / "metrics.json"] + write_figures(figure_series(log), out_dir, title,
                                                         metrics_context(sc).switch_times)
    written += [paper_figures.write(paper_figures.run_figure(log, paper_figures.figure_title(log)),
                                    out_dir / paper_figures.figure_name(log)),
                paper_figures.write(paper_figures.schematic_figure(log, f"Fig. 2: {title}"), out_dir / SCHEMATIC)]
    if mcap:
        write_run_mcap(log, out_dir / "run.mcap")
        written.append(out_dir / "run.mcap")
    return written


def write_compare(res: dict, logs: dict, out_dir: Path) -> list:
    """`avic compare --plot DIR`: the paper's figures of the comparison (avic_sim.paper_figures):
    Figs. 6-10 by their numbers (`fig7_flat_avic.png`: the AVIC + DLS run; the classical +
    DLS run where the paper draws it, `fig6_flat_classical.png`); compare_SCENARIO.png, classical
    and AVIC with DLS overlaid; manipulability.png, AVIC with DLS and DLS+SA; fig2_schematic.png,
    Fig. 2 with the arm of AVIC + DLS+SA; compare.json and report.md embedding them."""
    out_dir = Path(out_dir)
    name = res["scenario"]
    pf = paper_figures
    classical, avic = logs["classical+dls"], logs["avic+dls"]
    drawn = [log for log in (classical, avic) if log is avic or pf.figure_name(log).startswith("fig")]
    figures = [pf.write(pf.run_figure(log, pf.figure_title(log)), out_dir / pf.figure_name(log)) for log in drawn]
    figures += [
        pf.write(pf.comparison_figure([classical, avic], f"{name}: classical vs AVIC (DLS)"),
                 out_dir / f"compare_{name}.png"),
        pf.write(pf.manipulability_figure(logs["avic+dls"], logs["avic+dls-sa"], f"{name}: AVIC, DLS vs DLS+SA"),
                 out_dir / "manipulability.png"),
        pf.write(pf.schematic_figure(logs["avic+dls-sa"], f"Fig. 2: {name}, AVIC + DLS+SA"), out_dir / SCHEMATIC),
    ]
    (out_dir / "compare.json").write_text(strict_json.dumps(res) + "\n")
    red, gain = res["overshoot_reduction_pct"], res["manipulability_gain_pct"]
    lines = [f"# {name}: classical vs AVIC, DLS vs DLS+SA", "",
             "| run | overshoot per stiffness change (N) | mean manipulability (cm^2) |", "|---|---|---|"]
    for label, m in res["runs"].items():
        lines.append(f"| {label} | {', '.join(f'{v:.3f}' for v in m['force']['overshoot_N'])} | "
                     f"{m['manipulability']['mean'] * 1e4:.2f} |")
    lines += ["", f"Overshoot reduction, AVIC vs classical: best {red['best']:.2f} % (paper {red['paper']} %). "
              f"Manipulability gain, DLS+SA vs DLS: {gain['mean_index']:.2f} % (paper {gain['paper']} %).", ""]
    lines += [f"![{f.stem}]({f.name})" for f in figures]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    return figures + [out_dir / "compare.json", out_dir / "report.md"]
