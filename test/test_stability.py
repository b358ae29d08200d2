"""avic_control.stability: eq. 51's bound, eq. 48's Routh-Hurwitz root crossing, and the discrete
loop limits checked by stepping the actual loop (not the module's linearisation)."""
import math
import re
from pathlib import Path

import numpy as np
import pytest

from avic_control.impedance import AdaptiveImpedance
from avic_control.loop import ClosedLoop
from avic_control.plant.environment import Environment, StiffnessSchedule, Surface
from avic_control.scenario import load_scenario
from avic_control.stability import (UnstableGammaError, analyse, check_gamma, full_loop_model, model_key,
                                    ideal_servo_model, paper_bound)
from avic_control.trajectory import SurfaceTask

PAPER_DOC = Path(__file__).resolve().parents[1] / "docs" / "paper.md"
SCENARIOS = ("flat", "slope", "crack", "burr")


@pytest.fixture(scope="module")
def flat():
    return load_scenario("flat")


@pytest.fixture(scope="module")
def reports():
    return {name: analyse(load_scenario(name)) for name in SCENARIOS}


# --- eq. 51 and eq. 48 -----------------------------------------------------------------------

@pytest.mark.parametrize("m, b, xi, expected", [
    (1.0, 200.0, 0.001, 0.2 / 1.2),      # 0.1666667
    (1.0, 260.0, 0.001, 0.26 / 1.26),    # 0.2063492, flat's B
    (2.0, 100.0, 0.002, 0.2 / 2.2),      # 0.0909091
    (0.5, 300.0, 0.0005, 0.15 / 0.65),   # 0.2307692
])
def test_paper_bound_eq51_by_hand(m, b, xi, expected):
    """Eq. 51: gamma < b xi / (b xi + m)."""
    assert paper_bound(m, b, xi) == pytest.approx(expected, rel=1e-12)


def test_paper_bound_eq51_numbers():
    """The same four bounds as decimals, so a wrong formula cannot hide in the expected side."""
    got = [paper_bound(1, 200, 0.001), paper_bound(1, 260, 0.001),
           paper_bound(2, 100, 0.002), paper_bound(0.5, 300, 0.0005)]
    assert got == pytest.approx([0.1666667, 0.2063492, 0.0909091, 0.2307692], abs=1e-7)


def eq48(m, b, xi, k_e, gamma):
    """Eq. 48 from the loop: (m s^2 + b s)/k_e dF + dF + b Psi = 0 (eq. 34 with f_e = k_e (x_e' - e
    - x_e)), Psi xi s = (gamma/b)(1 - xi s) dF (eq. 35 with e^{-xi s} ~ 1 - xi s); times k_e xi s."""
    impedance = np.polymul([xi, 0.0], np.polyadd([m, b, 0.0], [k_e]))  # xi s (m s^2 + b s + k_e)
    adaptation = [-k_e * gamma * xi, k_e * gamma]                        # k_e gamma (1 - xi s)
    return np.polyadd(impedance, adaptation)


@pytest.mark.parametrize("m, b, xi", [(1.0, 260.0, 0.001), (1.0, 200.0, 0.001), (2.0, 100.0, 0.002)])
@pytest.mark.parametrize("k_e", [1000.0, 6000.0, 50000.0])
def test_eq48_is_hurwitz_exactly_below_eq51(m, b, xi, k_e):
    """Eq. 48 xi m s^3 + b xi s^2 + k_e xi (1-gamma) s + k_e gamma: roots cross at eq. 51's bound."""
    g = paper_bound(m, b, xi)
    coeffs = eq48(m, b, xi, k_e, g)
    np.testing.assert_allclose(coeffs, [xi * m, b * xi, k_e * xi * (1 - g), k_e * g], rtol=1e-12)
    assert np.roots(eq48(m, b, xi, k_e, 0.99 * g)).real.max() < 0
    assert np.roots(eq48(m, b, xi, k_e, 1.01 * g)).real.max() > 0
    # at the bound a pair sits on the imaginary axis at w = sqrt(k_e (1 - g) / m)
    r = np.roots(coeffs)
    pair = r[np.argmax(np.abs(r.imag))]
    w = math.sqrt(k_e * (1 - g) / m)
    assert abs(pair.real) < 1e-6 * w
    assert abs(pair.imag) == pytest.approx(w, rel=1e-6)


# --- discrete loop, ideal servo --------------------------------------------------------------

def _nonunit_radius(model, gamma) -> float:
    """Largest |lambda| of A(gamma) without the gamma-independent eigenvalues at 1 (free axis)."""
    ev = np.linalg.eigvals(model.A0 + gamma * (model.Ax + model.Ay))
    return float(np.abs(ev[np.abs(ev - 1) > 1e-6]).max())


def _ideal_servo_char(a, c, gamma):
    """Normal axis of the ideal-servo loop, by hand from AdaptiveImpedance's update with
    f_e,k = -k_e e_{k-1} (deviations): (z-1)^2 (z-1+a) + c z (z-1+gamma), a = b xi/m, c = k_e xi^2/m.
    At gamma = a it factors as (z-1+a)((z-1)^2 + c z), whose pair has product 1: |z| = 1."""
    return np.polyadd(np.polymul(np.polymul([1, -1], [1, -1]), [1, a - 1]), [c, c * (gamma - 1), 0.0])


@pytest.mark.parametrize("k_e", [6000.0, 8000.0, 10000.0])
def test_ideal_servo_limit_is_b_xi_over_m(flat, k_e):
    """flat, ideal servo: the hand-derived polynomial's roots are the model's and its limit is
    b xi / m = 0.26 for every k_e (the module's margin 1e-6 on |lambda| puts it < 1e-4 above)."""
    m, b, xi = 1.0, 260.0, 0.001
    assert (list(flat.avic["M"]), list(flat.avic["B"]), flat.period_s) == ([m, m], [b, b], xi)
    model = ideal_servo_model(flat, k_e)
    a, c = b * xi / m, k_e * xi ** 2 / m
    for g in (0.1, 0.98 * a, 1.02 * a):
        assert max(abs(np.roots(_ideal_servo_char(a, c, g)))) == pytest.approx(_nonunit_radius(model, g), abs=1e-7)
    assert max(abs(np.roots(_ideal_servo_char(a, c, a)))) == pytest.approx(1.0, abs=1e-12)
    assert 0.26 <= model.limit() < 0.26 + 1e-4


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def _growth(err, window=1000):
    """RMS of the force error in [window, 2 window) and in the last window, and the per-step
    log rate between the two window centres."""
    early, late = _rms(err[window:2 * window]), _rms(err[-window:])
    return early, late, math.log(late / early) / (len(err) - 2 * window)


def ideal_servo_run(scenario, k_e, gamma, steps, kick_m=1e-5):
    """Normal force error (N) of AdaptiveImpedance on a k_e spring, the tool reaching x_c one
    period later, from rest at f_e = f_d with the tool kick_m deeper."""
    a, dt, f_d = scenario.avic, scenario.period_s, scenario.force["desired_N"]
    n = np.asarray(scenario.surface["normal"], float)
    x_s = np.asarray(scenario.trajectory["start_m"], float)
    task = SurfaceTask.create(x_s, [0.0, 0.0], n, f_d)
    ctrl = AdaptiveImpedance(task, a["M"], a["B"], a["K_free"], [gamma, gamma], a["delta_x_e_m"],
                             contact_threshold=scenario.force["contact_threshold_N"], period_ns=scenario.period_ns)
    env = Environment(Surface(**scenario.surface), StiffnessSchedule([0.0], [k_e]))
    pen = f_d / k_e
    ctrl.state[:2] = (a["delta_x_e_m"] - pen) * n  # at rest: x_c = x_e' - e = x_s + pen n, e' = psi = 0
    x = x_s + (pen + kick_m) * n
    f_d_vec = task.desired_wrench()
    err = np.empty(steps)
    for k in range(steps):
        f_e = env.exerted_force(k * dt, x)
        err[k] = f_e @ n - f_d
        x = ctrl.step(k * dt, f_e, f_d_vec)
    return err


def test_ideal_servo_equilibrium_is_at_rest(flat):
    """Without the kick the brute-force loop stays at f_e = f_d (so the kick is the only input)."""
    err = ideal_servo_run(flat, 6000.0, 0.1, 2000, kick_m=0.0)
    assert np.abs(err).max() < 1e-9


@pytest.mark.parametrize("k_e", [6000.0, 10000.0])
def test_ideal_servo_limit_by_brute_force(flat, k_e):
    """flat, ideal servo, 20 000 steps: a kick decays at 0.98 x limit and grows at 1.02 x limit,
    at the rate of the model's dominant eigenvalue (within 5 %)."""
    model = ideal_servo_model(flat, k_e)
    limit = model.limit()
    for factor in (0.98, 1.02):
        early, late, rate = _growth(ideal_servo_run(flat, k_e, factor * limit, 20000))
        expected = math.log(_nonunit_radius(model, factor * limit))
        if factor < 1:
            assert late / early < 0.1, (k_e, factor, early, late)
        else:
            assert late / early > 10, (k_e, factor, early, late)
        assert rate == pytest.approx(expected, rel=0.05), (k_e, factor, rate, expected)


# --- discrete loop, full plant ---------------------------------------------------------------

def full_loop_run(k_e, gamma, steps, settle_steps=3000, kick_m_s=1e-4):
    """Normal force error (N) of the whole ClosedLoop (flat, k_e constant, contact point still,
    no noise, no Coulomb friction: the analysis' assumptions, set through scenario overrides):
    settled at gamma = 0.05, then gamma set and e' kicked by kick_m_s."""
    sc = load_scenario("flat", {
        "trajectory.velocity_m_s": [0.0, 0.0], "sensor.noise_std_N": 0.0,
        "robot.friction.coulomb_Nm": [0.0, 0.0, 0.0],
        "stiffness.times_s": [0.0], "stiffness.k_e_N_m": [k_e], "avic.gamma": [0.05, 0.05]})
    loop = ClosedLoop(sc, "avic", "dls")
    f_d = sc.force["desired_N"]
    for _ in range(settle_steps):
        sample = loop.step()
    assert abs(-sample.f_tool_true[0] - f_d) < 1e-3  # settled in contact at f_d
    loop.controller.gamma = np.array([gamma, gamma])
    loop.controller.state[2] += kick_m_s  # e'_x (normal axis)
    return np.array([-loop.step().f_tool_true[0] - f_d for _ in range(steps)])


def test_full_loop_limit_by_brute_force(flat):
    """flat, full plant at k_e = 6000 N/m (the smallest, setting the 0.187 limit), 20 000 steps:
    decays at 0.98 x limit, grows at 1.02 x limit, at the model's dominant rate (within 5 %)."""
    model = full_loop_model(flat, 6000.0)
    limit = model.limit()
    assert limit == pytest.approx(0.1874, abs=1e-4)
    for factor in (0.98, 1.02):
        early, late, rate = _growth(full_loop_run(6000.0, factor * limit, 20000))
        expected = math.log(_nonunit_radius(model, factor * limit))
        if factor < 1:
            assert late / early < 0.2, (factor, early, late)
        else:
            assert late / early > 5, (factor, early, late)
        assert rate == pytest.approx(expected, rel=0.05), (factor, rate, expected)


# --- check_gamma and docs/paper.md's table --------------------------------------------------------

@pytest.mark.parametrize("name, limit_4g, eq51_4g", [("flat", "0.1874", "0.2063"),
                                                     ("slope", "0.1852", "0.1935")])
def test_check_gamma_refuses_above_the_actual_limit_with_both_numbers(reports, name, limit_4g, eq51_4g):
    """check_gamma: above analyse()'s limit (at k_e = 6000 N/m) refused, quoting it and eq. 51's
    bound (the smaller axis' on slope: B = 250, 240); below accepted."""
    scenario = load_scenario(name)
    limit = reports[name].limit
    assert f"{limit:.4g}" == limit_4g
    check_gamma(scenario, 0.99 * limit)
    check_gamma(scenario, [0.99 * limit, 0.99 * limit])
    with pytest.raises(UnstableGammaError) as exc:
        check_gamma(scenario, 1.01 * limit)
    msg = str(exc.value)
    assert f"its actual limit is gamma < {limit_4g} (both axes)" in msg
    assert f"the paper's eq. 51 bound is gamma < {eq51_4g}" in msg
    assert "at k_e = 6000 N/m" in msg
    assert isinstance(exc.value, ValueError)  # the nodes refuse a parameter on ValueError


@pytest.mark.parametrize("gamma", [-0.01, float("nan"), float("inf"), [0.05, -0.05]])
def test_check_gamma_refuses_negative_or_non_finite(flat, gamma):
    with pytest.raises(UnstableGammaError, match="finite and >= 0"):
        check_gamma(flat, gamma)


def test_flat_limits_as_the_paper_doc_prints_them(reports):
    """docs/paper.md, 'Update-rate bound (eq. 51)', flat row: 0.206 | 0.260 | 0.187 (at k_e = 6000 N/m)."""
    rep = reports["flat"]
    assert rep.paper_bound == pytest.approx([0.2063492, 0.2063492], abs=1e-7)
    assert [round(v, 3) for v in rep.ideal_servo_limit.values()] == [0.260, 0.260, 0.260]
    assert {k: round(v, 3) for k, v in rep.full_loop_limit.items()} == {6000.0: 0.187, 8000.0: 0.209,
                                                                        10000.0: 0.230}
    assert min(rep.full_loop_limit, key=rep.full_loop_limit.get) == 6000.0


def _paper_doc_table() -> dict:
    text = PAPER_DOC.read_text()
    start = text.index("| scenario | eq. 51 | discrete loop, ideal servo |")
    rows = {}
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def test_the_paper_docs_gamma_table_is_what_analyse_computes(reports):
    """Every number of docs/paper.md's gamma table (eq. 51, ideal servo, full plant; 3 decimals)."""
    table = _paper_doc_table()
    assert sorted(table) == sorted(SCENARIOS)
    for name, (eq51, ideal, full) in table.items():
        rep = reports[name]
        x, y = (f"{b:.3f}" for b in rep.paper_bound)  # per axis, one number when equal
        assert eq51 == (x if x == y else f"{x}, {y}"), name
        assert {f"{v:.3f}" for v in rep.ideal_servo_limit.values()} == {ideal}, name
        assert re.match(rf"{rep.limit:.3f}\b", full), (name, full, rep.limit)
        at = re.search(r"at k_e = (\d+) N/m", full)
        if at:
            assert min(rep.full_loop_limit, key=rep.full_loop_limit.get) == float(at.group(1)), name


def test_the_model_cache_tells_apart_gains_that_differ_past_eight_digits():
    """check_gamma caches the full-loop models per model_key: B = 260 and 260 + 1e-9 are two
    loops (an array's str() in the key, 8 decimals, made them one)."""
    a = load_scenario("flat")
    b = load_scenario("flat", {"avic.B": [260.0 + 1e-9, 260.0 + 1e-9]})
    assert model_key(a) != model_key(b)
    assert model_key(a) == model_key(load_scenario("flat", {"avic.gamma": [0.01, 0.01]}))
