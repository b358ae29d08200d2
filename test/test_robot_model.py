"""Kinematics against finite differences and hand-derived values; Table 1's indices."""
import numpy as np
import pytest

from avic_control.robot_model import PlanarArm
from avic_sim import paper

ARM = PlanarArm.from_lengths([0.221, 0.156, 0.197], [0.25, 0.25, 0.25])
RNG = np.random.default_rng(7)
QS = [RNG.uniform(-2.5, 2.5, 3) for _ in range(5)] + [np.array([-0.85, 2.16, 0.39])]


def fd(fun, q, h=1e-6):
    return np.stack([(fun(q + h * e) - fun(q - h * e)) / (2 * h) for e in np.eye(q.size)], axis=-1)


def test_fk_hand_values():
    assert ARM.fk(np.zeros(3)) == pytest.approx([0.574, 0.0], abs=1e-15)
    # Elbow at 90 deg, wrist back at -90: x = L1 + L3, y = L2.
    assert ARM.fk(np.array([0.0, np.pi / 2, -np.pi / 2])) == pytest.approx([0.418, 0.156], abs=1e-12)
    assert ARM.link_points(np.zeros(3))[-1] == pytest.approx(ARM.fk(np.zeros(3)))


@pytest.mark.parametrize("q", QS)
def test_jacobian_and_derivatives_match_finite_differences(q):
    assert np.abs(ARM.jacobian(q) - fd(ARM.fk, q)).max() < 1e-9
    dJ = ARM.jacobian_derivatives(q)
    dJ_fd = fd(ARM.jacobian, q)  # (2, n, k)
    assert np.abs(np.moveaxis(dJ, 0, -1) - dJ_fd).max() < 1e-8
    for link in range(3):
        assert np.abs(ARM.com_jacobians(q)[link] - fd(lambda v: ARM.com_positions(v)[link], q)).max() < 1e-9


@pytest.mark.parametrize("q", QS)
def test_manipulability_gradient_matches_finite_differences(q):
    assert np.abs(ARM.manipulability_gradient(q) - fd(ARM.manipulability, q)).max() < 1e-8


def test_manipulability_is_zero_when_stretched_and_gradient_is_guarded():
    assert ARM.manipulability(np.zeros(3)) < 1e-12
    assert np.all(ARM.manipulability_gradient(np.zeros(3)) == 0)
    # Base joint does not change w (rotation of the whole arm).
    assert ARM.manipulability_gradient(QS[0])[0] == pytest.approx(0.0, abs=1e-12)


def test_two_link_manipulability_closed_form():
    arm = PlanarArm.from_lengths([0.3, 0.2], [1.0, 1.0])
    q = np.array([0.4, 1.1])
    assert arm.manipulability(q) == pytest.approx(0.3 * 0.2 * abs(np.sin(1.1)), rel=1e-12)


def test_table1_indices_match_within_rounding_of_the_printed_angles():
    """Every printed index is within 1.5 % of the index of its printed (rounded) angles."""
    for r in paper.TABLE1:
        for q, w in ((r[2:5], r[5]), (r[6:9], r[9])):
            assert ARM.manipulability(q) * 1e4 == pytest.approx(w, rel=0.015)


def test_the_best_index_over_the_self_motion_beats_a_fine_scan_and_reaches_the_point():
    import math

    from avic_control.scenario import build_arm, load_scenario

    arm = build_arm(load_scenario("crack"))
    p = np.array([0.165, -0.323])                                   # Table 1, row 17
    w, q = arm.max_manipulability(p)
    np.testing.assert_allclose(arm.fk(q), p, atol=1e-12)
    assert arm.within_limits(q) and w == pytest.approx(arm.manipulability(q))
    scan = max(arm.manipulability(q2) for i in range(20000)
               for q2 in arm.self_motion(p, 2 * math.pi * i / 20000))
    assert scan - 1e-9 <= w <= scan + 1e-6 * scan               # the refined optimum, not a sample's
    for q2 in arm.self_motion(p, 0.7):                              # both elbows, each on the point
        np.testing.assert_allclose(arm.fk(q2), p, atol=1e-12)
    assert arm.max_manipulability([0.6, 0.0]) == (pytest.approx(float("nan"), nan_ok=True), [])  # out of reach
