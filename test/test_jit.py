"""The kernels' machine code (avic_control.jit, avic_control.aot): a run loads the ahead-of-time
build without importing numba; a call with other argument types than those compiled gets the
plain function's answer from numba's JIT, never the compiled code misreading its arguments.
Each in a fresh process (the build is looked up once per process, at the first kernel call; one
that is not current is compiled there first, which a fresh checkout's first test does)."""
import os
import subprocess
import sys
import textwrap

import numpy as np


def run_python(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_a_sim_run_loads_the_compiled_kernels_without_importing_numba():
    out = run_python("""
        import sys
        from avic_control import jit
        from avic_sim.cli import main
        assert main(["sim", "flat", "--duration", "0.02", "--json"]) == 0
        served = {name: len(k.front.signatures) for name, k in jit.KERNELS.items()}
        print("numba" in sys.modules, served["avic_control.loop.run_steps"], served["avic_control.redundancy.clik_step"])
    """)
    assert out.split()[-3:] == ["False", "1", "1"]


def test_other_argument_types_get_the_plain_functions_answer_from_the_jit():
    out = run_python("""
        import sys
        import numpy as np
        from avic_control import robot_model

        lengths = np.array([0.3, 0.25, 0.1])
        q = np.array([0.4, -0.7, 0.2])
        reference = robot_model.tip.py_func(q, lengths)
        assert robot_model.tip(q, lengths) == reference
        compiled = list(robot_model.tip.signatures)
        assert "numba" not in sys.modules, "float64 arrays: the compiled code"
        read_only = q.copy()
        read_only.flags.writeable = False
        strided = np.repeat(q, 2)[::2]
        others = [(np.array([1, 0, 0]), lengths), (read_only, lengths), (strided, lengths),
                  (q.astype(np.float32), lengths), (q, np.array([3, 2, 1]))]
        for args in others:
            assert np.allclose(robot_model.tip(*args), robot_model.tip.py_func(*args), rtol=1e-6, atol=0), args
        added = [s for s in robot_model.tip.signatures if s not in compiled]
        print("numba" in sys.modules, len(compiled), len(added))
    """)
    assert out.split() == ["True", "1", "5"]


def test_numba_disabled_runs_the_plain_functions_to_the_same_numbers(tmp_path):
    """NUMBA_DISABLE_JIT=1 (debugging): the kernels are the plain functions, the run's numbers the
    compiled run's to 1e-9."""
    code = """
        import numpy as np
        from avic_control.scenario import load_scenario
        from avic_sim.simulator import run
        log = run(load_scenario("flat"), duration=0.3, progress=False)
        np.save(sys.argv[1], np.concatenate([log.wrench.ravel(), log.q.ravel(), log.x_c.ravel()]))
    """
    for tag, extra in (("compiled", {}), ("plain", {"NUMBA_DISABLE_JIT": "1"})):
        proc = subprocess.run([sys.executable, "-c", "import sys\n" + textwrap.dedent(code), str(tmp_path / tag)],
                              capture_output=True, text=True, timeout=900, env={**os.environ, **extra})
        assert proc.returncode == 0, proc.stderr[-3000:]
    compiled, plain = np.load(tmp_path / "compiled.npy"), np.load(tmp_path / "plain.npy")
    assert compiled.shape == plain.shape and compiled.size > 1000
    assert np.max(np.abs(compiled - plain)) <= 1e-9 * max(1.0, np.max(np.abs(compiled)))
