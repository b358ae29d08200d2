"""Environment: stiffness schedules (sec. 4), surface profiles and the contact force signs."""
import math

import numpy as np
import pytest

from avic_control.plant.environment import Environment, StiffnessSchedule, Surface

FLAT_SCHEDULE = StiffnessSchedule([0.0, 3.5, 7.0], [10000.0, 8000.0, 6000.0])  # sec. 4.1


@pytest.mark.parametrize("t, k_e", [
    (0.0, 10000.0), (3.4999, 10000.0), (3.5, 8000.0), (3.5001, 8000.0), (6.9999, 8000.0),
    (7.0, 6000.0), (10.0, 6000.0), (12.0, 6000.0), (-0.1, 10000.0),
])
def test_schedule_values_at_and_around_switches(t, k_e):
    assert FLAT_SCHEDULE(t) == k_e


def test_schedule_switch_times():
    assert FLAT_SCHEDULE.switch_times == (3.5, 7.0)
    assert StiffnessSchedule([0.0], [5000.0]).switch_times == ()


@pytest.mark.parametrize("times, k_e, match", [
    ([0.5, 3.5], [1.0, 2.0], "first switch time"),
    ([0.0, 3.5, 3.5], [1.0, 2.0, 3.0], "increasing"),
    ([0.0, 4.0, 2.0], [1.0, 2.0, 3.0], "increasing"),
    ([0.0, 4.0], [7000.0, -6000.0], "> 0"),
    ([0.0, 4.0], [7000.0, 0.0], "> 0"),
    ([0.0, 4.0], [7000.0], "one stiffness per switch time"),
    ([], [], "one stiffness per switch time"),
])
def test_schedule_validation(times, k_e, match):
    with pytest.raises(ValueError, match=match):
        StiffnessSchedule(times, k_e)


def wall(profile="flat", **feature):
    return Surface(profile, [0.165, 0.17], [1.0, 0.0], **feature)


def test_normal_is_normalised_and_tangent_follows():
    s = Surface("slope", [0.0, 0.0], [3.0, 4.0])
    np.testing.assert_allclose(s.normal, [0.6, 0.8])
    np.testing.assert_allclose(s.tangent, [-0.8, 0.6])
    np.testing.assert_allclose(wall().tangent, [0.0, 1.0])


def test_flat_penetration_and_force_signs():
    env = Environment(wall(), FLAT_SCHEDULE)
    p = np.array([0.170, 0.0])  # 5 mm into the material (x > 0.165)
    assert env.surface.penetration(p) == pytest.approx(0.005)
    assert env.in_contact(p)
    # The environment pushes the tool back out (-n); the tool exerts +k_e d n (eq. 37).
    np.testing.assert_allclose(env.force_on_tool(0.0, p), [-50.0, 0.0])
    np.testing.assert_allclose(env.exerted_force(0.0, p), [50.0, 0.0])
    np.testing.assert_allclose(env.force_on_tool(5.0, p), [-40.0, 0.0])  # k_e = 8000 after 3.5 s
    np.testing.assert_allclose(env.force_on_tool(7.0, p), [-30.0, 0.0])


def test_no_force_outside_the_material():
    env = Environment(wall(), FLAT_SCHEDULE)
    p = np.array([0.160, 0.05])
    assert env.surface.penetration(p) == pytest.approx(-0.005)
    assert not env.in_contact(p)
    np.testing.assert_array_equal(env.force_on_tool(1.0, p), [0.0, 0.0])
    assert not env.in_contact([0.165, 0.0])  # on the surface: d = 0, no force


def test_slope_penetration_and_force_direction():
    surf = Surface("slope", [0.15, 0.15], [1.0, -1.0])
    env = Environment(surf, StiffnessSchedule([0.0, 3.5, 7.0], [8000.0, 7000.0, 6000.0]))
    p = np.array([0.152, 0.148])  # 2 mm along +x and -y from the line x = y
    d = 0.004 / math.sqrt(2.0)
    assert surf.penetration(p) == pytest.approx(d)
    f = env.force_on_tool(0.0, p)
    np.testing.assert_allclose(f, -8000.0 * d * np.array([1.0, -1.0]) / math.sqrt(2.0))
    np.testing.assert_allclose(f, [-16.0, 16.0])
    # Moving along the tangent (1, 1)/sqrt(2) does not change the penetration.
    assert surf.penetration(p + 0.05 * surf.tangent) == pytest.approx(d)


def test_crack_groove_is_deeper():
    # Groove s in [-0.12, -0.05] (y in [0.05, 0.12]), 0.03 deep: floor at x = 0.195.
    surf = wall("crack", s_start_m=-0.12, s_end_m=-0.05, depth_m=0.03)
    assert surf.offset(-0.07) == 0.03
    assert surf.offset(-0.04) == 0.0 and surf.offset(-0.13) == 0.0
    assert surf.penetration([0.170, 0.10]) == pytest.approx(0.005 - 0.03)  # over the groove
    assert surf.penetration([0.200, 0.10]) == pytest.approx(0.005)  # 5 mm into its floor
    assert surf.penetration([0.170, 0.13]) == pytest.approx(0.005)  # before the groove
    env = Environment(surf, StiffnessSchedule([0.0, 4.0, 6.0], [7000.0, 6000.0, 5000.0]))
    np.testing.assert_array_equal(env.force_on_tool(1.5, [0.170, 0.10]), [0.0, 0.0])
    np.testing.assert_allclose(env.force_on_tool(1.5, [0.200, 0.10]), [-35.0, 0.0])
    # Sharp far edge (y = 0.05, s = s_start): a tool leaving the groove floor meets the full wall.
    np.testing.assert_allclose(env.force_on_tool(2.5, [0.195, 0.049]), [-210.0, 0.0])


def test_burr_stands_out():
    surf = wall("burr", s_start_m=-0.12, s_end_m=-0.05, height_m=0.005)
    assert surf.offset(-0.07) == -0.005
    assert surf.penetration([0.162, 0.10]) == pytest.approx(0.002)  # outside the wall, on the burr
    assert surf.penetration([0.162, 0.13]) == pytest.approx(-0.003)
    env = Environment(surf, StiffnessSchedule([0.0, 4.0, 6.0], [7000.0, 6000.0, 5000.0]))
    np.testing.assert_allclose(env.force_on_tool(5.0, [0.162, 0.10]), [-12.0, 0.0])


@pytest.mark.parametrize("args, match", [
    (("wavy", [0, 0], [1, 0]), "unknown surface profile"),
    (("flat", [0, 0], [0, 0]), "non-zero"),
    (("flat", [0, 0, 0], [1, 0]), "2-vectors"),
])
def test_surface_validation(args, match):
    with pytest.raises(ValueError, match=match):
        Surface(*args)


@pytest.mark.parametrize("profile, feature, match", [
    ("flat", {"depth_m": 0.01}, "takes no depth_m"),
    ("crack", {"s_start_m": 0.0, "s_end_m": 0.1}, "needs depth_m"),
    ("crack", {"s_start_m": 0.1, "s_end_m": 0.0, "depth_m": 0.01}, "s_start_m < s_end_m"),
    ("crack", {"s_start_m": 0.0, "s_end_m": 0.1, "depth_m": -0.01}, "> 0"),
    ("burr", {"s_start_m": 0.0, "s_end_m": 0.1, "depth_m": 0.01}, "takes no depth_m"),
])
def test_feature_validation(profile, feature, match):
    with pytest.raises(ValueError, match=match):
        wall(profile, **feature)


def test_a_stiffness_change_may_ramp_over_its_transition_time():
    ramped = StiffnessSchedule([0.0, 3.5, 7.0], [10000.0, 8000.0, 6000.0], transitions_s=[0.5, 1.0])
    for t, k_e in ((3.4999, 10000.0), (3.5, 10000.0), (3.75, 9000.0), (3.875, 8500.0), (4.0, 8000.0),
                   (6.9, 8000.0), (7.0, 8000.0), (7.25, 7500.0), (8.0, 6000.0), (20.0, 6000.0)):
        assert ramped(t) == pytest.approx(k_e, rel=1e-12), t
    assert StiffnessSchedule([0.0, 3.5], [10000.0, 8000.0], transitions_s=0.2).transitions_s == (0.2,)
    assert FLAT_SCHEDULE.transitions_s == (0.0, 0.0)          # the paper's steps
    for transitions, match in (([0.5], "one transition time per stiffness change"), ([-0.1, 0.0], ">= 0"),
                               ([4.0, 0.0], "must end by the next switch")):
        with pytest.raises(ValueError, match=match):
            StiffnessSchedule([0.0, 3.5, 7.0], [10000.0, 8000.0, 6000.0], transitions_s=transitions)
