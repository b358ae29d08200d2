"""The builders warm their piece's compiled kernels up (avic_control.jit.warm_up): a node's
first message, or a loop's first steps, compile nothing. In a fresh process, so that no other
test has compiled the kernels before."""
import subprocess
import sys
import textwrap

CHECK = """
    from avic_control import ft_processing, impedance, redundancy, robot_model
    from avic_control.loop import ClosedLoop
    from avic_control.plant import sensor
    from avic_control.scenario import load_scenario

    kernels = [redundancy.clik_step, impedance.{step}, ft_processing.filter_step, ft_processing.sample_check,
               sensor.sensor_sample, robot_model.angle_sum, redundancy.joint_rate]
    loop = ClosedLoop(load_scenario("flat"), "{controller}", "dls-sa")
    built = [list(k.signatures) for k in kernels]
    for _ in range(50):
        loop.step()
    assert all(len(s) == 1 for s in built), built
    assert [list(k.signatures) for k in kernels] == built, "a step compiled a new specialisation"
"""


def test_a_built_loop_compiles_nothing_in_its_first_steps():
    for controller, step in (("avic", "avic_step"), ("classical", "pbic_step")):
        code = textwrap.dedent(CHECK.format(controller=controller, step=step))
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]


def test_read_only_inputs_compile_nothing_new():
    """Messages decode to arrays numba types apart (read-only ones): the pieces copy them in."""
    code = textwrap.dedent("""
        import numpy as np
        from avic_control import ft_processing, redundancy
        from avic_control.build import build_ik, build_processor
        from avic_control.scenario import load_scenario

        sc = load_scenario("flat")
        ik, processor = build_ik(sc, "dls"), build_processor(sc)
        built = [list(k.signatures) for k in (redundancy.clik_step, ft_processing.filter_step)]
        raw, x_c = np.zeros(6), np.array([0.15, 0.15])
        raw.flags.writeable = x_c.flags.writeable = False
        processor.process(0.0, raw, 0.1)
        ik.step(x_c)
        assert [list(k.signatures) for k in (redundancy.clik_step, ft_processing.filter_step)] == built
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_ik_resolvers_per_step_kernels_are_warm_once_it_is_built():
    """ik_resolver answers each pose with the IK step, the joint rate and the manipulability of its
    command: none of their kernels compiles (or loads from the cache: 6 ms) at the first pose."""
    code = textwrap.dedent("""
        import numpy as np
        from avic_control import redundancy, robot_model
        from avic_control.build import build_ik
        from avic_control.scenario import load_scenario

        ik = build_ik(load_scenario("flat"), "dls")
        kernels = (redundancy.clik_step, redundancy.joint_rate, robot_model.manipulability_index)
        built = [list(k.signatures) for k in kernels]
        assert all(len(s) == 1 for s in built), built
        q_prev = ik.q.copy()
        q = ik.step(ik.arm.fk(ik.q) + np.array([1e-4, 0.0])).copy()
        redundancy.joint_rate(q, q_prev, ik.xi)
        ik.arm.manipulability(q)
        assert [list(k.signatures) for k in kernels] == built
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
