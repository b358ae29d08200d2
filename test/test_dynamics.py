"""ArmDynamics (eq. 12-13) against the COM Jacobians, closed forms, finite differences and energy."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from avic_control.plant.dynamics import ArmDynamics
from avic_control.robot_model import PlanarArm

G = 9.81


def paper_arm():
    return PlanarArm.from_lengths([0.221, 0.156, 0.197], [0.25, 0.25, 0.25])


def four_link_arm():
    # Not thin rods: COM and inertia given, so every term of H is exercised.
    return PlanarArm.from_lengths([0.3, 0.25, 0.2, 0.1], [1.2, 0.8, 0.5, 0.3],
                                  com=[0.12, 0.1, 0.09, 0.04], inertia=[0.011, 0.006, 0.002, 0.0007])


ARMS = [paper_arm, four_link_arm]


def h_from_com_jacobians(arm, q):
    """H = sum_i m_i Jc_i^T Jc_i + I_i a_i a_i^T straight from the kinematic model."""
    n = arm.n
    H = np.zeros((n, n))
    for i, Jc in enumerate(arm.com_jacobians(q)):
        a = (np.arange(n) <= i).astype(float)
        H += arm.masses[i] * Jc.T @ Jc + arm.inertia[i] * np.outer(a, a)
    return H


@pytest.mark.parametrize("make_arm", ARMS)
def test_mass_matrix_spd_and_equal_to_com_jacobian_form(make_arm):
    arm = make_arm()
    dyn = ArmDynamics(arm)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, arm.n)
        H = dyn.mass_matrix(q)
        np.testing.assert_allclose(H, H.T, atol=1e-15)
        assert np.linalg.eigvalsh(H).min() > 0
        np.testing.assert_allclose(H, h_from_com_jacobians(arm, q), rtol=1e-12, atol=1e-15)
        extra = np.full(arm.n, 0.0287)
        np.testing.assert_allclose(dyn.mass_matrix(q, extra), H + np.diag(extra), atol=1e-15)


@pytest.mark.parametrize("make_arm", ARMS)
def test_mass_matrix_derivatives_match_finite_differences(make_arm):
    arm = make_arm()
    dyn = ArmDynamics(arm)
    q = np.random.default_rng(2).uniform(-2, 2, arm.n)
    D = dyn.mass_matrix_derivatives(q)
    eps = 1e-6
    for k in range(arm.n):
        dq = np.zeros(arm.n)
        dq[k] = eps
        fd = (dyn.mass_matrix(q + dq) - dyn.mass_matrix(q - dq)) / (2 * eps)
        np.testing.assert_allclose(D[k], fd, atol=1e-9)


@pytest.mark.parametrize("make_arm", ARMS)
def test_hdot_minus_2c_is_skew_and_hdot_matches_trajectory(make_arm):
    arm = make_arm()
    dyn = ArmDynamics(arm)
    rng = np.random.default_rng(3)
    q0, v, a = rng.uniform(-2, 2, arm.n), rng.normal(size=arm.n), rng.normal(size=arm.n)

    def q_of(t):  # a smooth joint trajectory
        return q0 + v * t + 0.5 * a * t**2

    for t in (0.0, 0.3, 0.7):
        q, qd = q_of(t), v + a * t
        hdot = np.tensordot(qd, dyn.mass_matrix_derivatives(q), axes=1)
        eps = 1e-6
        hdot_fd = (dyn.mass_matrix(q_of(t + eps)) - dyn.mass_matrix(q_of(t - eps))) / (2 * eps)
        np.testing.assert_allclose(hdot, hdot_fd, atol=1e-8)
        N = hdot - 2 * dyn.coriolis_matrix(q, qd)
        np.testing.assert_allclose(N, -N.T, atol=1e-14)
        np.testing.assert_allclose(dyn.coriolis_matrix(q, qd) @ qd, dyn.coriolis_torque(q, qd), atol=1e-13)


def test_single_thin_rod_closed_form():
    m, L = 0.7, 0.4
    dyn = ArmDynamics(PlanarArm.from_lengths([L], [m]))
    for q in (-1.0, 0.0, 0.6, 2.5):
        np.testing.assert_allclose(dyn.mass_matrix([q]), [[m * L**2 / 3]], rtol=1e-14)
        np.testing.assert_allclose(dyn.gravity_torque([q]), [m * G * L / 2 * np.cos(q)],
                                   rtol=1e-14, atol=1e-16)
        np.testing.assert_allclose(dyn.coriolis_torque([q], [3.0]), [0.0], atol=1e-16)
        # Pendulum: qdd = (tau - m g L/2 cos q) / (m L^2 / 3)
        qdd = dyn.forward_dynamics([q], [0.0], [0.1], np.zeros(2))
        np.testing.assert_allclose(qdd, [(0.1 - m * G * L / 2 * np.cos(q)) / (m * L**2 / 3)], rtol=1e-12)


def test_two_link_closed_form():
    """Textbook 2R (Spong): H, C (Christoffel) and g with COM offsets and inertias."""
    l1, lc1, lc2, m1, m2, I1, I2 = 0.3, 0.12, 0.1, 1.5, 0.9, 0.02, 0.01
    dyn = ArmDynamics(PlanarArm.from_lengths([l1, 0.25], [m1, m2], com=[lc1, lc2], inertia=[I1, I2]))
    q, qd = np.array([0.4, -1.1]), np.array([0.8, -1.7])
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    H = np.array([[m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2,
                   m2 * (lc2**2 + l1 * lc2 * c2) + I2],
                  [m2 * (lc2**2 + l1 * lc2 * c2) + I2, m2 * lc2**2 + I2]])
    h = -m2 * l1 * lc2 * s2
    C = np.array([[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], 0.0]])
    g = np.array([(m1 * lc1 + m2 * l1) * G * np.cos(q[0]) + m2 * lc2 * G * np.cos(q.sum()),
                  m2 * lc2 * G * np.cos(q.sum())])
    np.testing.assert_allclose(dyn.mass_matrix(q), H, rtol=1e-13)
    np.testing.assert_allclose(dyn.coriolis_matrix(q, qd), C, atol=1e-14)
    np.testing.assert_allclose(dyn.gravity_torque(q), g, rtol=1e-13)


@pytest.mark.parametrize("make_arm", ARMS)
def test_forward_dynamics_solves_eq13_with_tool_force_and_rotor_inertia(make_arm):
    arm = make_arm()
    n = arm.n
    dyn = ArmDynamics(arm, gravity=(0.5, -9.81), viscous=np.linspace(0.01, 0.04, n),
                      coulomb=np.linspace(0.05, 0.2, n), coulomb_velocity=1e-2)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qd, tau = rng.uniform(-2, 2, n), 0.05 * rng.normal(size=n), rng.normal(size=n)
        f_tool = rng.normal(size=2) * 10
        extra = rng.uniform(0.01, 0.05, n)
        qdd = dyn.forward_dynamics(q, qd, tau, f_tool, extra)
        lhs = (dyn.mass_matrix(q, extra) @ qdd + dyn.coriolis_matrix(q, qd) @ qd
               + dyn.gravity_torque(q) + dyn.friction_torque(qd))
        np.testing.assert_allclose(lhs, tau + arm.jacobian(q).T @ f_tool, atol=1e-12)


def test_gravity_is_gradient_of_potential():
    arm = four_link_arm()
    dyn = ArmDynamics(arm, gravity=(1.0, -9.81))
    q = np.array([0.3, -0.8, 1.9, -0.4])
    eps = 1e-6
    grad = [(dyn.potential_energy(q + eps * e) - dyn.potential_energy(q - eps * e)) / (2 * eps)
            for e in np.eye(4)]
    np.testing.assert_allclose(dyn.gravity_torque(q), grad, atol=1e-8)


def test_friction_is_viscous_plus_smooth_coulomb():
    dyn = ArmDynamics(paper_arm(), viscous=[0.01] * 3, coulomb=[0.05] * 3, coulomb_velocity=1e-3)
    f = dyn.friction_torque([0.0, 1.0, -1e-3])
    np.testing.assert_allclose(f, [0.0, 0.01 + 0.05, -1e-5 - 0.05 * np.tanh(1.0)], rtol=1e-12)


def test_energy_is_conserved_without_friction_and_torque():
    arm = paper_arm()
    dyn = ArmDynamics(arm)
    extra = np.full(3, 0.0287)
    zero3, zero2 = np.zeros(3), np.zeros(2)

    def rhs(t, x):
        return np.concatenate([x[3:], dyn.forward_dynamics(x[:3], x[3:], zero3, zero2, extra)])

    x0 = np.array([0.3, 0.8, -0.5, 2.0, -3.0, 4.0])
    sol = solve_ivp(rhs, (0.0, 1.0), x0, method="DOP853", rtol=1e-11, atol=1e-12,
                    t_eval=np.linspace(0, 1, 201))
    kinetic = np.array([dyn.kinetic_energy(x[:3], x[3:], extra) for x in sol.y.T])
    energy = kinetic + np.array([dyn.potential_energy(x[:3]) for x in sol.y.T])
    # Relative to the energy that is exchanged (the potential's zero is arbitrary).
    assert np.max(np.abs(energy - energy[0])) / np.max(kinetic) < 1e-4
    assert np.ptp(kinetic) > 0.1 * np.max(kinetic)  # the motion really trades energy


def test_wrong_shapes_raise():
    arm = paper_arm()
    with pytest.raises(ValueError, match="viscous"):
        ArmDynamics(arm, viscous=[0.1, 0.1])
    with pytest.raises(ValueError, match="gravity"):
        ArmDynamics(arm, gravity=(0.0, -9.81, 0.0))
    with pytest.raises(ValueError, match="coulomb_velocity"):
        ArmDynamics(arm, coulomb_velocity=0.0)
