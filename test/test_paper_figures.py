"""The paper's figures (avic_sim.paper_figures), checked by what a reader needs, from the
matplotlib objects: panel titles, axis labels with units, legend entries, the lines each panel
draws (the run's series in mm, N, s), the insets and zoomed panels and their ranges, the file
names under the paper's numbers; Table 1's printed indices sit at the run's samples nearest their
positions; Fig. 2's schematic names what the paper's names, draws the arm at its labelled instants
by forward kinematics and never inside the material, the crack empty; `avic compare --plot` writes
them and report.md embeds them."""
import re

import numpy as np
import pytest

from avic_control.scenario import build_arm, build_environment, load_scenario
from avic_sim import cli, figures, paper, report
from avic_sim import paper_figures as pf
from avic_sim.simulator import run

DURATION_S = 3.0      # the crack is crossed from 1 s to 2.4 s


@pytest.fixture(scope="module")
def crack():
    sc = load_scenario("crack")
    return {name: run(sc, ctrl, ik, duration=DURATION_S, progress=False)
            for name, ctrl, ik in (("classical", "classical", "dls"), ("dls", "avic", "dls"), ("dls_sa", "avic", "dls-sa"))}


def test_a_run_whose_last_step_went_unanswered_still_gets_its_figure(crack):
    """Seen: SIGINT to run_sim.sh's nodes left the recording's last step without the chain's
    answer (x_c, f_d, psi, q_cmd NaN in its RunLog row), and `avic analyze` failed drawing
    ("Axis limits cannot be NaN or Inf")."""
    import dataclasses

    log = crack["dls"]
    unanswered = {name: np.array(getattr(log, name), dtype=float) for name in ("x_c", "f_d", "psi", "q_cmd")}
    for values in unanswered.values():
        values[-1] = np.nan
    fig = pf.run_figure(dataclasses.replace(log, **unanswered), "partial")
    assert all(np.isfinite(ax.get_ylim()).all() for ax in fig.axes), [ax.get_ylim() for ax in fig.axes]


def _lines(ax) -> dict:
    return {line.get_label(): np.column_stack([line.get_xdata(), line.get_ydata()]) for line in ax.get_lines()}


def test_the_surface_polyline_has_the_crack_with_vertical_edges():
    surface = build_environment(load_scenario("crack")).surface        # wall x = 0.165, crack s in [-0.12, -0.05]
    points = surface.polyline(-0.2, 0.1)
    depth = 0.03
    assert np.allclose(points, [[0.165, -0.03], [0.165, 0.05], [0.165 + depth, 0.05], [0.165 + depth, 0.12],
                                [0.165, 0.12], [0.165, 0.27]])
    assert surface.coordinate([0.2, 0.12]) == pytest.approx(-0.05)
    assert len(build_environment(load_scenario("flat")).surface.polyline(-0.1, 0.1)) == 2


@pytest.fixture(scope="module")
def full():
    """classical + DLS and AVIC + DLS over each scenario's whole 10 s (every stiffness switch)."""
    return {name: {ctrl: run(load_scenario(name), ctrl, "dls", progress=False) for ctrl in ("classical", "avic")}
            for name in ("flat", "slope", "crack", "burr")}


def _legend(ax) -> list:
    return [text.get_text() for text in ax.get_legend().get_texts()]


def _window(line, t0, t1) -> np.ndarray:
    t, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    return y[(t >= t0) & (t <= t1)]


@pytest.mark.parametrize("name", ["flat", "slope", "crack", "burr"])
def test_the_run_figure_is_position_and_force_against_time_with_the_penetration_steps(full, name):
    log = full[name]["avic"]
    fig = pf.run_figure(log, pf.figure_title(log))
    ax_a, ax_b = fig.axes
    assert ax_a.get_title().startswith("(a) position tracking") and ax_b.get_title() == "(b) force tracking"
    assert (ax_a.get_ylabel(), ax_b.get_ylabel(), ax_b.get_xlabel()) == (
        "position along $n$ (mm)", "force along $n$ (N)", "t (s)")
    assert _legend(ax_a) == ["material", "surface", "commanded $x_c$", "tool $x$", "stiffness switch"]
    assert _legend(ax_b) == ["desired $f_d$", "exerted $f_e$", "stiffness switch"]
    lines_a, lines_b = _lines(ax_a), _lines(ax_b)
    surface = build_environment(log.scenario).surface
    # the tool along the inward normal, mm, against time
    assert np.allclose(lines_a["tool $x$"], np.column_stack([log.t, (log.x - surface.origin) @ surface.normal * 1e3]))
    assert np.allclose(lines_b["exerted $f_e$"], np.column_stack([log.t, pf.normal_forces(log)[0]]))
    switches = [line.get_xdata()[0] for line in ax_b.get_lines() if line.get_linestyle() == ":"]
    assert switches == list(log.scenario.stiffness_times[1:])
    # before each switch and at the end, the tool is f_d / k_e into the material (steps >= 0.47 mm)
    tool = next(line for line in ax_a.get_lines() if line.get_label() == "tool $x$")
    for end, k_e in zip(list(log.scenario.stiffness_times[1:]) + [10.0], log.scenario.stiffness.k_e):
        assert _window(tool, end - 0.2, end).mean() == pytest.approx(20.0 / k_e * 1e3, abs=0.05)
    assert fig.get_suptitle() == {"flat": "Fig. 7, flat: AVIC + DLS", "slope": "Fig. 8, slope: AVIC + DLS",
                                  "crack": "Fig. 9, crack: AVIC + DLS", "burr": "Fig. 10, burr: AVIC + DLS"}[name]


@pytest.mark.parametrize("name", ["crack", "burr"])
def test_after_a_crack_or_burr_a_boxed_inset_leaves_the_edge_spikes_out(full, name):
    log = full[name]["avic"]
    fig = pf.run_figure(log, name)
    ax_b = fig.axes[1]
    f_e = pf.normal_forces(log)[0]
    spike = f_e[(log.t > 0.9) & (log.t < 2.6)].max()        # the tool crosses the edges at 1 s and 2.4 s
    assert spike > 50.0 and ax_b.get_ylim()[1] > spike
    (inset,) = ax_b.child_axes
    t0, t1 = inset.get_xlim()
    assert 2.4 < t0 < 4.0 and t1 == 10.0                   # after the feature, both switches (4 s, 6 s) in it
    lo, hi = inset.get_ylim()
    after = f_e[log.t >= t0]
    assert hi < 30.0 < spike and lo <= after.min() and hi >= after.max()
    assert inset.get_title() == f"after the {name}"
    fig.canvas.draw()       # the inset sits right of the far edge (2.4 s): it hides no spike
    assert inset.get_window_extent().x0 > ax_b.transData.transform((2.5, 0.0))[0]


@pytest.mark.parametrize("name", ["flat", "slope", "crack", "burr"])
def test_the_comparison_keeps_both_runs_visible_and_zooms_on_each_switch(full, name):
    logs = [full[name]["classical"], full[name]["avic"]]
    fig = pf.comparison_figure(logs, name)
    titles = [ax.get_title() for ax in fig.axes]
    ax_a, ax_b, ax_c = fig.axes[:3]
    assert titles[0].startswith("(a) position tracking") and titles[1] == "(b) force tracking"
    assert titles[2].startswith("(c) force error")
    assert ax_c.get_ylabel() == "force error $f_e - f_d$ (N)" and ax_c.get_xlabel() == "t (s)"
    assert _legend(ax_b) == ["desired $f_d$", "$f_e$, classical + DLS", "$f_e$, AVIC + DLS", "stiffness switch"]
    assert _legend(ax_c) == ["classical + DLS", "AVIC + DLS", "stiffness switch"]
    # the first run wide and pale under the second's thin dashes: both show where they coincide
    classical, avic = (next(line for line in ax_c.get_lines() if line.get_label() == lab)
                       for lab in ("classical + DLS", "AVIC + DLS"))
    assert classical.get_linewidth() >= 2 * avic.get_linewidth() and classical.get_linestyle() == "-"
    assert avic.get_linestyle() == "--" and classical.get_color() != avic.get_color()
    # one zoomed panel per switch, bracketing it, its y-range the two runs' error around it
    zooms = fig.axes[3:]
    times = logs[0].scenario.stiffness_times[1:]
    assert len(zooms) == len(times) == 2
    for k, (zoom, ts) in enumerate(zip(zooms, times)):
        t0, t1 = zoom.get_xlim()
        assert t0 < ts < t1 and t1 - t0 < 1.0
        assert zoom.get_title().startswith(f"({'de'[k]}) at t = {ts:g} s: $k_e$")
        lo, hi = zoom.get_ylim()
        for log in logs:
            f_e, f_d = pf.normal_forces(log)
            err = (f_e - f_d)[(log.t >= t0) & (log.t <= t1)]
            assert lo <= err.min() and err.max() <= hi
        assert hi - lo < 15.0
    if name in ("crack", "burr"):
        spike = max((pf.normal_forces(log)[0] - 20.0)[(log.t > 0.9) & (log.t < 2.6)].max() for log in logs)
        assert spike > 30.0 and all(zoom.get_ylim()[1] < spike for zoom in zooms)
        (inset,) = ax_b.child_axes
        assert inset.get_ylim()[1] < 30.0 < 20.0 + spike and 2.4 < inset.get_xlim()[0] < 4.0
    else:
        assert ax_b.child_axes == []


def test_each_run_figure_is_named_by_the_papers_number():
    names = {(sc, ctrl): pf.figure_name(run(load_scenario(sc), ctrl, "dls", duration=0.01, progress=False))
             for sc in ("flat", "slope", "crack", "burr") for ctrl in ("classical", "avic")}
    assert names == {("flat", "classical"): "fig6_flat_classical.png", ("flat", "avic"): "fig7_flat_avic.png",
                     ("slope", "classical"): "slope_classical.png", ("slope", "avic"): "fig8_slope_avic.png",
                     ("crack", "classical"): "crack_classical.png", ("crack", "avic"): "fig9_crack_avic.png",
                     ("burr", "classical"): "burr_classical.png", ("burr", "avic"): "fig10_burr_avic.png"}


def test_manipulability_with_table_1_at_the_nearest_samples(crack):
    fig = pf.manipulability_figure(crack["dls"], crack["dls_sa"], "crack")
    lines = _lines(fig.axes[0])
    for log, column, name in ((crack["dls"], 5, "DLS"), (crack["dls_sa"], 9, "DLS+SA")):
        assert np.allclose(lines[f"{name}, this run"], np.column_stack([log.t, log.manipulability * 1e4]))
        points = lines[f"{name}, Table 1 (printed)"]
        assert np.array_equal(points[:, 1], paper.TABLE1[:, column])
        # row 1 is the start (y 17.0 cm); the path runs at 5 cm/s, so row 9 (2.85 cm) is met at
        # ~2.83 s; the 3 s run ends at y = 2 cm, nearest to every later row
        assert points[0, 0] == 0.0 and points[8, 0] == pytest.approx((17.0 - 2.85) / 5, abs=0.02)
        assert np.all(points[9:, 0] == log.t[-1])


# --- Fig. 2, the schematic -------------------------------------------------------------------

@pytest.fixture(scope="module")
def schematic():
    """Fig. 2 over a whole crack run of AVIC + DLS+SA (its arm is clear of the wall from 4 s on)."""
    log = run(load_scenario("crack"), "avic", "dls-sa", progress=False)
    return log, pf.schematic_figure(log, "Fig. 2: crack")


def _texts(fig) -> list:
    return [t for ax in fig.axes for t in ax.texts if t.get_text().strip()]


def _arm_lines(ax) -> list:
    """The arms drawn: the lines of 4 points (base, joints 2 and 3, tool) from the base (0, 0)."""
    return [np.column_stack([line.get_xdata(), line.get_ydata()]) for line in ax.get_lines()
            if len(line.get_xdata()) == 4 and line.get_linestyle() == "-"
            and np.allclose([line.get_xdata()[0], line.get_ydata()[0]], 0.0)]


def test_fig2_names_the_links_angles_frames_masses_and_sensor(schematic):
    log, fig = schematic
    arm = build_arm(log.scenario)
    texts = " | ".join(t.get_text() for t in _texts(fig))
    for i, length in enumerate(arm.lengths, start=1):      # config/robot.yaml: 0.221, 0.156, 0.197 m
        assert f"$L_{i}$ = {length * 100:.1f} cm" in texts and f"$q_{i}$" in texts and f"$m_{i}$" in texts
    for name in ("$x_0$", "$y_0$", "base frame {0}", "$x_t$", "$y_t$", "tool frame {t}", "$n$", "crack"):
        assert name in texts, name
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend == ["material, $k_e$ = 7,000 N/m (t < 4 s)", "material, $k_e$ = 6,000 N/m (4-6 s)",
                      "material, $k_e$ = 5,000 N/m (t > 6 s)", "surface", "tool path", "arm at later instants",
                      "arm at t = 4.0 s", "centre of mass of link i ($m_i$, at $L_{ci}$ = $L_i$/2)",
                      "F/T sensor (wrist)"]


def test_fig2_labels_do_not_overlap(schematic):
    _, fig = schematic
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [(t.get_text(), t.get_window_extent(renderer)) for t in _texts(fig)]
    assert {"$q_1$", "$q_2$", "$q_3$", "$x_t$", "$y_t$", "tool frame {t}", "t = 4.0 s"} <= {text for text, _ in boxes}
    overlaps = [(a, b) for i, (a, box_a) in enumerate(boxes) for b, box_b in boxes[i + 1:] if box_a.overlaps(box_b)]
    assert overlaps == []


def test_fig2_draws_the_runs_arm_at_its_labelled_instants_never_inside_the_material(schematic):
    log, fig = schematic
    arm, surface = build_arm(log.scenario), build_environment(log.scenario).surface
    ax = fig.axes[0]
    instants = sorted(float(t.get_text()[4:-2]) for t in _texts(fig) if t.get_text().startswith("t = "))
    assert instants == [4.0, 7.0, 10.0]
    lines = _arm_lines(ax)
    assert len(lines) == 3
    for line, t in zip(sorted(lines, key=lambda p: -p[-1, 1]), instants):   # the tool moves down the wall
        k = int(round(t / log.scenario.period_s))
        assert np.allclose(line, arm.link_points(log.q[k]) * 100)          # forward kinematics of the logged q
        _assert_outside(line / 100, surface)


def _assert_outside(points, surface):
    """No link of the arm through `points` (m) inside the material; the tool tip pressed into it by
    its contact deflection f_e / k_e (< 5 mm) at most, and the last link no deeper."""
    tip = max(surface.penetration(points[-1]), 0.0)
    assert tip < 0.005
    for i, (a, b) in enumerate(zip(points[:-1], points[1:])):
        depth = max(surface.penetration(a + u * (b - a)) for u in np.linspace(0, 1, 400))
        assert depth <= (tip if i == len(points) - 2 else 0.0) + 1e-9, (i, depth)


def _filled(ax, point_cm) -> bool:
    paths = [p.get_path().transformed(p.get_patch_transform()) for p in ax.patches if p.get_fill()]
    paths += [path for c in ax.collections for path in c.get_paths()]
    return any(path.contains_point(point_cm) for path in paths)


def test_fig2_draws_the_material_in_stiffness_zones_the_crack_empty_the_burr_solid(schematic):
    log, fig = schematic
    ax = fig.axes[0]
    # crack: wall x = 16.5 cm, groove 3 cm deep over y = 5..12 cm; the material behind it, none inside
    inside = [(x, y) for x in np.linspace(16.7, 19.3, 6) for y in np.linspace(5.3, 11.7, 6)]
    assert not any(_filled(ax, p) for p in inside)
    assert all(_filled(ax, p) for p in [(19.8, 8.0), (16.8, 14.0), (16.8, 2.0), (16.8, -20.0)])
    # the stiffness zones: k_e changes at 4 s and 6 s, the path at 5 cm/s from y = 17 cm: y = -3, -13 cm
    zones = [p for p in ax.patches if p.get_label().startswith("material")]
    spans = [sorted({round(y, 6) for y in p.get_xy()[:, 1]})[::len(set(p.get_xy()[:, 1])) - 1] for p in zones]
    assert spans[0][0] == pytest.approx(-3.0) and spans[1] == pytest.approx([-13.0, -3.0])
    # burr: 5 mm standing out of the wall over the same interval, filled
    burr = run(load_scenario("burr"), "avic", "dls-sa", duration=3.0, progress=False)   # the arm never clear
    ax = pf.schematic_figure(burr, "Fig. 2: burr").axes[0]
    assert "arm reaching the run's first point (the run's arm is never clear)" in \
        [t.get_text() for t in ax.get_legend().get_texts()]
    (line,) = _arm_lines(ax)                                   # the clear pose reaching x(0), instead
    assert np.allclose(line[-1] / 100, burr.x[0])
    assert np.allclose(np.hypot(*np.diff(line / 100, axis=0).T), build_arm(burr.scenario).lengths)
    _assert_outside(line / 100, build_environment(burr.scenario).surface)
    assert all(_filled(ax, (x, y)) for x in (16.1, 16.3) for y in (6.0, 8.5, 11.0))
    assert not _filled(ax, (16.1, 14.0)) and not _filled(ax, (16.1, 3.0))


@pytest.mark.parametrize("name, figures", [
    ("flat", ["fig6_flat_classical", "fig7_flat_avic", "compare_flat"]),
    ("crack", ["fig9_crack_avic", "compare_crack"]),
])
def test_avic_compare_plot_writes_the_figures_and_the_report(tmp_path, capsys, name, figures):
    out = tmp_path / "cmp"
    assert cli.main(["compare", name, "--transitions", "", "--set", "duration_s=2.0", "--plot", str(out)]) == 0
    report = (out / "report.md").read_text()
    for figure in figures + ["manipulability", "fig2_schematic"]:
        assert (out / f"{figure}.png").stat().st_size > 10_000 and f"![{figure}]({figure}.png)" in report
    drawn = {p.stem for p in out.glob("*.png")}
    assert {f for f in drawn if re.match(r"fig([6-9]|10)_|compare_", f)} == set(figures)
    assert "tracking" not in drawn
    assert "| avic+dls-sa |" in report and (out / "compare.json").is_file()


def test_every_figure_of_a_run_spells_the_methods_one_way(tmp_path, monkeypatch):
    """avic sim --out's figures (report.write_run) title the run 'AVIC + DLS+SA', as the legends do."""
    titles = {}

    def keep(plt, fig, path):
        titles[path.name] = fig.get_suptitle()
        plt.close(fig)
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    log = run(load_scenario("flat"), "avic", "dls-sa", duration=0.2, progress=False)
    report.write_run(log, {}, tmp_path, mcap=False)
    assert len(titles) >= 6 and titles["fig7_flat_avic.png"] == "Fig. 7, flat: AVIC + DLS+SA"
    assert titles["force.png"] == "flat: AVIC + DLS+SA"
    assert all(title.endswith("flat: AVIC + DLS+SA") for title in titles.values()), titles
