"""avic compare's transition study: the overshoot reduction of AVIC against classical PBIC when
the stiffness change is a step (the paper's schedules) and when it ramps (docs/paper.md)."""
import pytest

from avic_control.scenario import ScenarioError, load_scenario
from avic_sim.compare import transition_study, with_transition


def test_the_reduction_is_nil_for_the_step_and_grows_with_a_ramp():
    flat = load_scenario("flat", {"duration_s": 5.0})      # one change, 10000 -> 8000 N/m at 3.5 s
    step, ramp = transition_study(flat, (0.0, 0.5), progress=False)
    # The step moves the force by 4 N within one period, for both controllers alike.
    assert step["classical_N"] == pytest.approx([4.199], abs=0.005)
    assert step["avic_N"] == pytest.approx([4.195], abs=0.005)
    assert step["reduction_pct"] == pytest.approx([0.10], abs=0.05)
    # Ramped over 0.5 s, AVIC's adaptation follows the change; classical PBIC's error grows with it.
    assert ramp["classical_N"] == pytest.approx([0.2995], abs=0.002)
    assert ramp["avic_N"] == pytest.approx([0.1860], abs=0.002)
    assert ramp["reduction_pct"] == pytest.approx([37.9], abs=0.5)


def test_a_transition_time_is_a_scenario_key():
    sc = load_scenario("flat", {"stiffness.transition_s": [0.2, 0.4]})
    assert sc.stiffness.transitions_s == (0.2, 0.4)
    assert sc.stiffness(3.6) == pytest.approx(9000.0)
    assert with_transition(sc, 0.0).stiffness.transitions_s == (0.0, 0.0)
    assert with_transition(sc, 0.0).raw["stiffness"]["transition_s"] == 0.0
    assert sc.raw["stiffness"]["transition_s"] == [0.2, 0.4]   # the original is untouched
    with pytest.raises(ScenarioError, match="stiffness.transition_s: a transition must end by the next switch"):
        load_scenario("flat", {"stiffness.transition_s": 4.0})
    with pytest.raises(ScenarioError, match="stiffness.transition_s: expected 2 values"):
        load_scenario("flat", {"stiffness.transition_s": [0.1]})


def test_table1_beside_the_most_the_arm_reaches_there():
    from avic_control.scenario import build_arm
    from avic_sim.compare import table1_reachable
    from avic_sim.simulator import run

    crack = load_scenario("crack")
    logs = {"dls_sa": run(crack, "avic", "dls-sa", progress=False)}
    rows = table1_reachable(build_arm(crack), logs)
    assert [r["row"] for r in rows] == list(range(1, 18))
    assert rows[0]["max_at_printed_sa_cm2"] == pytest.approx(757.85, abs=0.01)
    assert rows[16]["max_at_printed_sa_cm2"] == pytest.approx(972.82, abs=0.01)
    for r in rows:
        assert r["dls_sa_cm2"] <= r["max_at_dls_sa_cm2"] + 1e-6        # nothing beats the optimum
    # from row 11 on, DLS+SA sits on the self-motion's optimum
    assert all(r["max_at_dls_sa_cm2"] - r["dls_sa_cm2"] < 0.01 for r in rows[10:])
    assert rows[0]["max_at_dls_sa_cm2"] - rows[0]["dls_sa_cm2"] > 100.0  # at the seed: far from it
