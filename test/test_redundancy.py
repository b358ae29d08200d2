"""Pseudo-inverse, DLS with variable damping, null-space motion, Yoshikawa's step, CLIK."""
import numpy as np
import pytest

from avic_control.redundancy import (IkResolver, dls_inverse, gradient_projection, null_space_projector,
                                     pseudo_inverse, variable_damping, yoshikawa_step)
from avic_control.robot_model import PlanarArm

PERIOD_NS = 1_000_000   # 1 ms

ARM = PlanarArm.from_lengths([0.221, 0.156, 0.197], [0.25, 0.25, 0.25])
Q = np.array([-0.85, 2.16, 0.39])


def test_variable_damping_eq7_uses_the_smallest_singular_value():
    assert variable_damping(0.06, kappa=0.05, lambda_max=0.03) == 0.0
    assert variable_damping(0.05, 0.05, 0.03) == 0.0
    assert variable_damping(0.025, 0.05, 0.03) == pytest.approx(0.75 * 0.03**2)
    assert variable_damping(0.0, 0.05, 0.03) == pytest.approx(0.03**2)


def test_dls_equals_pinv_without_damping_and_away_from_singularities():
    J = ARM.jacobian(Q)
    assert np.abs(dls_inverse(J, 0.0) - np.linalg.pinv(J)).max() < 1e-12
    assert np.abs(pseudo_inverse(J) - np.linalg.pinv(J)).max() < 1e-12
    sigma_min = np.linalg.svd(J, compute_uv=False)[-1]
    assert sigma_min > 0.05  # so the default kappa applies no damping here


def test_null_space_motion_leaves_the_end_effector_fixed():
    J = ARM.jacobian(Q)
    P = null_space_projector(J)
    assert np.abs(J @ P).max() < 1e-12
    # Follow the self-motion manifold with small projected steps: the tool stays put.
    q = Q.copy()
    x0 = ARM.fk(q)
    for _ in range(200):
        J = ARM.jacobian(q)
        q = q + 1e-3 * null_space_projector(J) @ ARM.manipulability_gradient(q) / 0.07
        q = q + pseudo_inverse(ARM.jacobian(q)) @ (x0 - ARM.fk(q))  # second-order drift correction
    assert np.abs(ARM.fk(q) - x0).max() < 1e-9
    assert ARM.manipulability(q) > ARM.manipulability(Q)


def test_yoshikawa_step_has_norm_k1_over_2_and_raises_w():
    J = ARM.jacobian(Q)
    z = ARM.manipulability_gradient(Q)
    step = yoshikawa_step(J, z, k1=0.6)
    assert np.linalg.norm(step) == pytest.approx(0.3, rel=1e-12)
    assert z @ step > 0  # ascent direction of w
    assert np.abs(J @ step).max() < 1e-12
    assert np.allclose(gradient_projection(J, z, 2.0), 2.0 * null_space_projector(J) @ z)
    with pytest.raises(ValueError):
        yoshikawa_step(J, z, k1=1.5)


def test_clik_tracks_a_line_and_sa_raises_manipulability():
    runs = {}
    for method in ("dls", "dls-sa"):
        ik = IkResolver(ARM, method=method, kappa=0.05, lambda_max=0.03, k1=0.5, period_ns=PERIOD_NS)
        q0 = ik.solve([0.165, 0.17], Q)
        ik.reset(q0)
        ws, errs = [], []
        for k in range(2000):
            x_c = np.array([0.165, 0.17 - 0.05 * k * 1e-3])
            q = ik.step(x_c)
            errs.append(np.linalg.norm(ARM.fk(q) - x_c))
            ws.append(ARM.manipulability(q))
        runs[method] = (max(errs[10:]), np.mean(ws))
    assert runs["dls"][0] < 1e-6 and runs["dls-sa"][0] < 1e-3
    assert runs["dls-sa"][1] > runs["dls"][1]


def test_joint_limits_are_respected_and_bad_config_is_refused():
    arm = PlanarArm.from_lengths([0.221, 0.156, 0.197], [0.25] * 3, joint_limits=[[-1, 1]] * 3)
    ik = IkResolver(arm, period_ns=PERIOD_NS)
    ik.reset([0.9, 0.9, 0.9])
    q = ik.step([0.0, 0.5])
    assert np.all(np.abs(q) <= 1.0)
    with pytest.raises(ValueError):
        IkResolver(arm, method="jacobian-transpose", period_ns=PERIOD_NS)
    with pytest.raises(ValueError):
        IkResolver(arm, k1=2.0, period_ns=PERIOD_NS)


def reference_clik_step(arm, q, x_c, kappa, lambda_max, k1, period_s):
    """The compiled step by the general matrix forms: SVD, solve, the projector formed."""
    J = arm.jacobian(q)
    lam_sq = variable_damping(np.linalg.svd(J, compute_uv=False).min(), kappa, lambda_max)
    dq = dls_inverse(J, lam_sq) @ (x_c - arm.fk(q))
    if k1 > 0:
        dq = dq + period_s * yoshikawa_step(J, arm.manipulability_gradient(q), k1)
    return arm.clip_to_limits(q + dq)


@pytest.mark.parametrize("method", ["dls", "dls-sa"])
def test_the_compiled_clik_step_equals_the_matrix_forms_on_random_states(method):
    arm = PlanarArm.from_lengths([0.221, 0.156, 0.197], [0.25] * 3, joint_limits=[[-2.0, 2.0]] * 3)
    ik = IkResolver(arm, method=method, kappa=0.05, lambda_max=0.03, k1=0.7, period_ns=2_000_000)
    rng = np.random.default_rng(7)
    damped = clipped = 0
    for _ in range(500):
        q = rng.uniform(-2.0, 2.0, 3)
        if rng.random() < 0.5:                               # half of them near the stretched arm (singular)
            q[1:] = rng.normal(0.0, 0.03, 2)
        x_c = arm.fk(q) + rng.normal(0.0, 0.05, 2)
        ik.reset(q)
        got = ik.step(x_c)
        want = reference_clik_step(arm, q, x_c, 0.05, 0.03, 0.7 if method == "dls-sa" else 0.0, 2e-3)
        assert np.abs(got - want).max() < 1e-9, (q, x_c)      # the SVD's rounding near w = 0
        damped += np.linalg.svd(arm.jacobian(q), compute_uv=False).min() < 0.05
        clipped += bool(np.any(np.abs(got) == 2.0))
    assert damped > 150 and clipped > 10       # both branches were exercised
