"""The sweep and stability-map figures (avic_sim.figures), checked by what a reader needs from the
matplotlib objects: titles, axis labels as names and symbols with units (figures.QUANTITIES),
values in those units, tick labels as typed and not rotated, the colour bar named, the
unstable points marked and named once."""
import numpy as np
import pytest

from avic_sim import figures

GAMMAS = [0.02, 0.1, 0.2]
TRANSITIONS = [0.0, 0.05, 0.5, 1.0]


def _row(point: dict, k: int, stable: bool = True, status: str = "ok") -> dict:
    """A sweep table row: the point's values and metrics made from k (SI units)."""
    return {**point, "status": status, "stable": stable, "force.rms_error_N": 0.1 * k,
            "force.overshoot_N.0": 1.0 + k, "force.overshoot_N.1": 2.0 + k, "position.rms_error_m": 1e-4 * k,
            "manipulability.mean": 0.06 + 1e-4 * k, "contact_lost_fraction": 0.001 * k}


@pytest.fixture
def grid_rows() -> list:
    rows = []
    for i, g in enumerate(GAMMAS):
        for j, tr in enumerate(TRANSITIONS):
            rows.append(_row({"avic.gamma": g, "stiffness.transition_s": tr}, 10 * i + j, stable=g < 0.2,
                             status="failed" if (i, j) == (0, 3) else "ok"))
    return rows


def _ticks(labels) -> list:
    return [(t.get_text(), t.get_rotation()) for t in labels]


def test_a_heatmap_names_its_axes_and_colour_bar_with_units(grid_rows):
    axes = [("avic.gamma", GAMMAS), ("stiffness.transition_s", TRANSITIONS)]
    fig = figures.sweep_heatmap_figure(grid_rows, axes, "position.rms_error_m", "flat: rms position error")
    ax, bar = fig.axes
    assert (ax.get_ylabel(), ax.get_xlabel()) == ("update rate γ", "transition time (s)")
    assert bar.get_ylabel() == "rms position error (mm)" and ax.get_title() == "flat: rms position error"
    assert _ticks(ax.get_xticklabels()) == [("0", 0.0), ("0.05", 0.0), ("0.5", 0.0), ("1", 0.0)]
    assert _ticks(ax.get_yticklabels()) == [("0.02", 0.0), ("0.1", 0.0), ("0.2", 0.0)]
    image = ax.get_images()[0].get_array()
    assert image[1, 2] == pytest.approx(12 * 1e-4 * 1e3)          # mm, the colour bar's unit
    assert np.ma.is_masked(image[0, 3]) or np.isnan(image[0, 3])   # the failed point: blank
    marks = next(line for line in ax.get_lines() if line.get_label() == "γ unstable (loop check)")
    assert list(zip(marks.get_xdata(), marks.get_ydata())) == [(0, 2), (1, 2), (2, 2), (3, 2)]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["γ unstable (loop check)"]


def test_the_line_figure_labels_each_metric_with_its_unit_and_the_axis_with_its_symbol():
    bs = [100.0, 260.0, 420.0]
    rows = [_row({"avic.B": b}, k, stable=b > 100) for k, b in enumerate(bs)]
    fig = figures.sweep_line_figure(rows, "avic.B", bs, "flat: the metrics over damping B (N s/m)")
    assert [ax.get_ylabel() for ax in fig.axes] == [
        "rms force error (N)", "peak force error at a switch (N)", "rms position error (mm)",
        "mean manipulability w (cm²)", "contact lost (% of the run)"]
    assert fig.axes[-1].get_xlabel() == "damping B (N s/m)"
    assert _ticks(fig.axes[-1].get_xticklabels()) == [("100", 0.0), ("260", 0.0), ("420", 0.0)]
    assert fig.get_suptitle() == "flat: the metrics over damping B (N s/m)"
    overshoot = fig.axes[1].get_lines()[0].get_ydata()
    assert list(overshoot) == [2.0, 3.0, 4.0]                     # the largest over the switches
    assert list(fig.axes[4].get_lines()[0].get_ydata()) == pytest.approx([0.0, 0.1, 0.2])   # %
    assert fig.axes[0].get_legend() is not None and all(ax.get_legend() is None for ax in fig.axes[1:])


def test_a_key_without_an_entry_is_shown_as_it_is_and_long_tick_labels_turn():
    assert figures.quantity_label("ik.k1") == "null-space gain $k_1$"
    assert figures.quantity_label("plant.friction") == "plant.friction"
    values = [0.001234, 0.002345, 0.003456, 0.004567, 0.005678, 0.006789, 0.00789, 0.00891, 0.009123, 0.0101]
    rows = [_row({"plant.friction": v}, k) for k, v in enumerate(values)]
    fig = figures.sweep_line_figure(rows, "plant.friction", values, "t")
    assert fig.axes[-1].get_xlabel() == "plant.friction"
    assert {t.get_rotation() for t in fig.axes[-1].get_xticklabels()} == {30.0}


def test_sweep_figures_title_each_file_with_the_scenario(grid_rows, tmp_path):
    axes = [("avic.gamma", GAMMAS), ("stiffness.transition_s", TRANSITIONS)]
    written = figures.sweep_figures(grid_rows, axes, tmp_path, "flat")
    assert [p.name for p in written] == ["sweep_force_rms_error_N.png", "sweep_force_overshoot_N.png",
                                         "sweep_position_rms_error_m.png", "sweep_manipulability_mean.png",
                                         "sweep_contact_lost_fraction.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


def test_the_stability_map_names_b_and_gamma_with_units():
    result = {"gammas": [0.05, 0.2], "bs": [100.0, 260.0],
              "outcome": {(0.05, 100.0): "settled", (0.2, 100.0): "contact lost", (0.05, 260.0): "settled",
                          (0.2, 260.0): "ringing"},
              "bounds": {100.0: {"paper_eq51": 0.0909, "loop": 0.0837}, 260.0: {"paper_eq51": 0.2063, "loop": 0.1874}}}
    fig = figures.stability_map_figure(result, "flat: measured outcome of each run")
    (ax,) = fig.axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("damping B (N s/m)", "update rate γ")
    assert ax.get_title() == "flat: measured outcome of each run"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "settled", "ringing", "contact lost", "paper, eq. 51", "implemented loop, linear limit"]


def test_a_run_stopped_before_a_switch_draws_no_switch_after_its_end(tmp_path, monkeypatch):
    """Seen: the figures of a run stopped at 2.1 s (Ctrl-C) drew flat's switches at 3.5 and 7 s,
    and their axes ran to 7.3 s, two thirds of each figure empty."""
    drawn = {}

    def keep(plt, fig, path):
        drawn[path.name] = [line.get_xdata()[0] for ax in fig.axes for line in ax.get_lines()
                            if line.get_linestyle() == ":"]
        plt.close(fig)
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    t = np.arange(0, 2.13, 0.001)
    n = len(t)
    series = {"t": t, "x": np.zeros((n, 2)), "x_ref": np.zeros((n, 2)), "f_n": np.full(n, 20.0),
              "f_d_n": np.full(n, 20.0), "f_err": np.zeros(n), "manipulability": np.full(n, 0.05),
              "psi": np.zeros((n, 2))}
    figures.write_figures(series, tmp_path, "stopped", switch_times=(1.0, 3.5, 7.0))
    assert drawn["force.png"] == [1.0] and all(set(xs) <= {1.0} for xs in drawn.values()), drawn
