"""The paper's figures (avic_sim.paper_figures), checked by their data: the lines each panel draws
are the run's series in the paper's units (cm, N, s), the surface profile holds the crack, Table 1's
printed indices sit at the run's samples nearest their positions, the arm poses are the forward
kinematics of the logged angles; `avic compare --plot` writes them and report.md embeds them."""
import numpy as np
import pytest

from avic_control.scenario import build_arm, build_environment, load_scenario
from avic_sim import cli, paper
from avic_sim import paper_figures as pf
from avic_sim.simulator import run

DURATION_S = 3.0      # the crack is crossed from 1 s to 2.4 s


@pytest.fixture(scope="module")
def crack():
    sc = load_scenario("crack")
    return {name: run(sc, ctrl, ik, duration=DURATION_S, progress=False)
            for name, ctrl, ik in (("classical", "classical", "dls"), ("dls", "avic", "dls"), ("dls_sa", "avic", "dls-sa"))}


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


def test_tracking_panels_draw_the_runs_in_cm_and_newtons(crack):
    logs = [crack["classical"], crack["dls"]]
    fig = pf.tracking_figure(logs, "crack")
    (ax_a, ax_b) = fig.axes
    a, b = _lines(ax_a), _lines(ax_b)
    # (a): y across, x up (a wall of normal x); the surface, x_c and x of each run
    surface = build_environment(logs[0].scenario).surface
    assert a["surface"][:, 1].max() == pytest.approx((0.165 + 0.03) * 100)     # the crack's bottom
    assert np.allclose(a["surface"], surface.polyline(*sorted(a["surface"][[0, -1], 0] / 100 - 0.17))[:, ::-1] * 100)
    for log in logs:
        name = pf.label(log)
        assert np.allclose(a[f"x, {name}"], log.x[:, ::-1] * 100) and np.allclose(a[f"x_c, {name}"], log.x_c[:, ::-1] * 100)
        f_e, f_d = pf.normal_forces(log)
        assert np.allclose(b[f"f_e, {name}"], np.column_stack([log.t, f_e]))
    assert np.allclose(b["f_d"][:, 1], 20.0)
    # a 3 s crack run has no stiffness switch yet (4 s, 6 s): none drawn
    assert set(b) == {"f_d", "f_e, classical + DLS", "f_e, AVIC + DLS"}
    fig = pf.tracking_figure([run(load_scenario("flat"), "avic", "dls", duration=4.0, progress=False)], "flat")
    switches = [line.get_xdata()[0] for line in fig.axes[1].get_lines() if line.get_label().startswith("_")]
    assert switches == [3.5]


def test_manipulability_with_table_1_at_the_nearest_samples(crack):
    fig = pf.manipulability_figure(crack["dls"], crack["dls_sa"], "crack")
    lines = _lines(fig.axes[0])
    for log, column, name in ((crack["dls"], 5, "DLS"), (crack["dls_sa"], 9, "DLS-SA")):
        assert np.allclose(lines[f"{name}, this run"], np.column_stack([log.t, log.manipulability * 1e4]))
        points = lines[f"{name}, Table 1 (printed)"]
        assert np.array_equal(points[:, 1], paper.TABLE1[:, column])
        # row 1 is the start (y 17.0 cm); the path runs at 5 cm/s, so row 9 (2.85 cm) is met at
        # ~2.83 s; the 3 s run ends at y = 2 cm, nearest to every later row
        assert points[0, 0] == 0.0 and points[8, 0] == pytest.approx((17.0 - 2.85) / 5, abs=0.02)
        assert np.all(points[9:, 0] == log.t[-1])


def test_the_arm_is_drawn_at_even_instants_by_forward_kinematics(crack):
    log = crack["dls_sa"]
    fig = pf.arm_figure(log, "crack", poses=4)
    poses = [line for line in fig.axes[0].get_lines() if line.get_linestyle() == "-" and len(line.get_xdata()) == 4]
    arm = build_arm(log.scenario)
    ks = np.linspace(0, len(log.t) - 1, 4).round().astype(int)
    assert len(poses) == 4
    for line, k in zip(poses, ks):
        assert np.allclose(np.column_stack([line.get_xdata(), line.get_ydata()]), arm.link_points(log.q[k]) * 100)


def test_avic_compare_plot_writes_the_figures_and_the_report(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", "crack", "--transitions", "", "--set", "duration_s=2.0", "--plot", str(out)]) == 0
    report = (out / "report.md").read_text()
    for name in ("tracking", "manipulability", "arm"):
        assert (out / f"{name}.png").stat().st_size > 10_000 and f"![{name}]({name}.png)" in report
    assert "| avic+dls-sa |" in report and (out / "compare.json").is_file()
