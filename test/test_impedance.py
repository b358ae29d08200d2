"""PBIC and AVIC against hand-derived behaviour on an ideal 1-D servo (x_k = x_c,k-1)."""
import numpy as np
import pytest

from avic_control.impedance import AdaptiveImpedance, ClassicalImpedance
from avic_control.timebase import seconds
from avic_control.trajectory import SurfaceTask

PERIOD_NS = 1_000_000   # 1 ms

TASK = SurfaceTask.create(start=[0.165, 0.17], velocity=[0.0, 0.0], normal=[1.0, 0.0], desired_force=20.0)
F_D = TASK.desired_wrench()
SCHEDULE = ((0.0, 10000.0), (3.5, 8000.0), (7.0, 6000.0))


def k_e_at(t):
    return [k for ts, k in SCHEDULE if t >= ts][-1]


def run_ideal(ctrl, T=10.0):
    """Wall at x = 0.165 m; the tool reaches x_c one step later (ctrl's period); returns t and the normal force."""
    dt = seconds(ctrl.period_ns)
    x = TASK.start.copy()
    ts, fs = [], []
    for k in range(int(T / dt) + 1):
        t = k * dt
        f_e = k_e_at(t) * max(x[0] - 0.165, 0.0) * np.array([1.0, 0.0])
        ts.append(t)
        fs.append(f_e[0])
        x = ctrl.step(t, f_e, F_D)
    return np.array(ts), np.array(fs)


def avic(gamma=0.1):
    return AdaptiveImpedance(TASK, M=[1, 1], B=[260, 260], K_free=[40, 40], gamma=[gamma, gamma],
                             delta_x_e=0.002, contact_threshold=1.0, period_ns=PERIOD_NS)


def test_avic_steady_state_error_vanishes_after_every_stiffness_step():
    t, f = run_ideal(avic())
    for end in (3.5, 7.0, 10.0 + 1e-3):
        window = (t > end - 0.2) & (t < end)
        assert np.abs(f[window] - 20.0).max() < 1e-3


def test_classical_keeps_the_eq25_steady_state_error():
    K = 4000.0  # a stiff target makes eq. 25's error large enough to see clearly
    ctrl = ClassicalImpedance(TASK, M=[1, 1], B=[200, 200], K=[K, 0], k_e_nominal=10000.0, period_ns=PERIOD_NS)
    t, f = run_ideal(ctrl)
    x_r_minus_x_e = 20.0 / 10000.0
    for end, k_e in ((3.5, 10000.0), (7.0, 8000.0), (10.001, 6000.0)):
        eq25 = K / (K + k_e) * (k_e * x_r_minus_x_e - 20.0)
        window = (t > end - 0.2) & (t < end)
        assert np.mean(f[window] - 20.0) == pytest.approx(eq25, abs=1e-6)
    assert eq25 == pytest.approx(-3.2)  # last window: 4000/(4000 + 6000) * (6000 * 0.002 - 20)


def test_sign_convention_low_force_pushes_into_the_surface():
    ctrl = avic()
    ctrl.step(0.0, np.array([5.0, 0.0]), F_D)   # in contact, too little force
    x1 = ctrl.step(1e-3, np.array([5.0, 0.0]), F_D)
    assert x1[0] > TASK.start[0]                 # deeper along the inward normal (+x)
    ctrl = avic()
    ctrl.step(0.0, np.array([50.0, 0.0]), F_D)  # too much force
    x2 = ctrl.step(1e-3, np.array([50.0, 0.0]), F_D)
    assert x2[0] < x1[0]


def test_psi_update_is_eq35_with_the_previous_error():
    ctrl = avic(gamma=0.2)
    ctrl.step(0.0, np.array([15.0, 0.0]), F_D)         # stores (f_d - f_e) = 5 N
    assert ctrl.psi == pytest.approx([0.0, 0.0])       # the first step had no previous error
    ctrl.step(1e-3, np.array([18.0, 0.0]), F_D)
    assert ctrl.psi == pytest.approx([0.2 * 5.0 / 260, 0.0])


def test_free_space_uses_k_free_and_holds_psi():
    ctrl = avic()
    x = ctrl.step(0.0, np.zeros(2), F_D)
    assert not ctrl.in_contact
    # e'' = (-f_d - K_free e)/M with e = delta n: the command starts to move in.
    assert ctrl.state[2] == pytest.approx(1e-3 * (-20.0 - 40.0 * 0.002))
    assert x[0] > 0.165


def test_gain_changes_are_bumpless():
    ctrl = avic()
    for k in range(500):
        ctrl.step(k * 1e-3, np.array([15.0, 0.0]), F_D)
    b_psi = ctrl.B * ctrl.psi
    x_before = ctrl.estimated_surface(0.5) - ctrl.state[:2]
    ctrl.set_gains(B=[300, 300], gamma=[0.05, 0.05])
    assert ctrl.B * ctrl.psi == pytest.approx(b_psi)
    assert ctrl.estimated_surface(0.5) - ctrl.state[:2] == pytest.approx(x_before)
    cl = ClassicalImpedance(TASK, [1, 1], [200, 200], [40, 0], 10000.0, period_ns=PERIOD_NS)
    x0 = cl.step(0.0, np.array([15.0, 0.0]), F_D)
    cl.set_gains(0.0, F_D, k_e_nominal=5000.0, f_d_new=2 * F_D)
    assert cl.reference(0.0, 2 * F_D) - cl.state[:2] == pytest.approx(x0)


def test_invalid_gains_are_refused():
    with pytest.raises(ValueError, match="B must be > 0"):
        AdaptiveImpedance(TASK, [1, 1], [0, 260], [40, 40], [0.1, 0.1], 0.002, period_ns=PERIOD_NS)
    with pytest.raises(ValueError, match="delta_x_e"):
        AdaptiveImpedance(TASK, [1, 1], [260, 260], [40, 40], [0.1, 0.1], -0.001, period_ns=PERIOD_NS)
    with pytest.raises(ValueError, match="gamma"):
        AdaptiveImpedance(TASK, [1, 1], [260, 260], [40, 40], [-0.1, 0.1], 0.002, period_ns=PERIOD_NS)


def test_the_compiled_steps_equal_the_equations_in_vector_form_on_random_states():
    """pbic_step and avic_step against eq. 20-21 and 32-35 written on numpy 2-vectors."""
    rng = np.random.default_rng(3)
    task = SurfaceTask.create([0.15, 0.15], [0.0075, -0.002], [0.6, -0.8], 20.0)
    M, B, K, gamma, dt = np.array([1.0, 2.0]), np.array([260.0, 180.0]), np.array([40.0, 15.0]), np.array([0.05, 0.12]), 2e-3
    period_ns = 2_000_000
    pbic = ClassicalImpedance(task, M, B, K, k_e_nominal=8000.0, period_ns=period_ns)
    avic_ = AdaptiveImpedance(task, M, B, K, gamma, delta_x_e=0.002, contact_threshold=1.0, period_ns=period_ns)
    contacts = 0
    for _ in range(300):
        t, f_e, f_d = rng.uniform(0, 10), rng.normal(0, 2.0, 2) * rng.choice([0.1, 10.0]), rng.normal(0, 20.0, 2)
        E, Ed = rng.normal(0, 1e-3, 2), rng.normal(0, 1e-2, 2)
        pbic.state = np.concatenate([E, Ed])
        x_c = pbic.step(t, f_e, f_d)
        Ed = Ed + dt * (f_e - f_d - B * Ed - K * E) / M
        E = E + dt * Ed
        x_r = task.surface_point(t) + f_d / 8000.0
        np.testing.assert_allclose(np.concatenate([x_c, pbic.state]), np.concatenate([x_r - E, E, Ed]), rtol=0, atol=1e-15)

        e, ed, psi, prev = (rng.normal(0, s, 2) for s in (1e-3, 1e-2, 1e-2, 5.0))
        avic_.state = np.concatenate([e, ed, psi, prev])
        x_c = avic_.step(t, f_e, f_d)
        contact = np.linalg.norm(f_e) >= 1.0
        if contact:
            psi = psi + gamma * prev / B
            edd = (f_e - f_d - B * (ed + psi)) / M
        else:
            edd = (f_e - f_d - B * ed - K * e) / M
        ed = ed + dt * edd
        e = e + dt * ed
        assert avic_.in_contact == contact
        np.testing.assert_allclose(np.concatenate([x_c, avic_.state, avic_.force_error]),
                                   np.concatenate([avic_.estimated_surface(t) - e, e, ed, psi, f_d - f_e, f_e - f_d]),
                                   rtol=0, atol=1e-14)
        contacts += contact
    assert 50 < contacts < 250


SLOTS = ("adaptive", "state", "M", "B", "K", "k_e_nominal", "K_free", "gamma", "delta_x_e", "contact_threshold",
         "period_s", "start", "velocity", "normal")   # compiled_args' layout (the module docstring)


def test_compiled_args_give_every_gain_a_slot_of_its_own():
    """A different value for every gain: each law's in its own slot, the state by reference,
    NaN in the other law's slots (PBIC's M is not in gamma's slot, nor its k_e_nominal in
    delta_x_e's)."""
    pbic = ClassicalImpedance(TASK, M=[1.5, 1.25], B=[260, 250], K=[400, 300], k_e_nominal=9000.0, period_ns=2_000_000)
    avic_ = AdaptiveImpedance(TASK, M=[1.5, 1.25], B=[260, 250], K_free=[40, 30], gamma=[0.1, 0.2],
                              delta_x_e=0.002, contact_threshold=2.0, period_ns=2_000_000)
    p, a = (dict(zip(SLOTS, ctrl.compiled_args(), strict=True)) for ctrl in (pbic, avic_))
    assert (p["adaptive"], a["adaptive"]) == (False, True)
    assert p["state"] is pbic.state and a["state"] is avic_.state
    for ctrl, slots, own, other in ((pbic, p, ("M", "B", "K", "k_e_nominal"),
                                     ("K_free", "gamma", "delta_x_e", "contact_threshold")),
                                    (avic_, a, ("M", "B", "K_free", "gamma", "delta_x_e", "contact_threshold"),
                                     ("K", "k_e_nominal"))):
        for name in own:
            np.testing.assert_array_equal(slots[name], getattr(ctrl, name), err_msg=name)
        for name in other:
            assert np.all(np.isnan(slots[name])), name
        assert slots["period_s"] == 2e-3
        for name, value in zip(("start", "velocity", "normal"), TASK.path):
            assert slots[name] is value, name
