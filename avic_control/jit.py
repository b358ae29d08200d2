"""The one decorator of the compiled kernels (numba, nopython mode).

What is compiled is the arithmetic of each piece of the control step, one kernel per piece:
the plant's physics substeps (plant.robot.integrate, 10 per control period), the simulated
F/T sensor (plant.sensor.sensor_sample), the F/T chain (ft_processing.filter_step), the
outer loops (impedance.pbic_step, avic_step) and the IK (redundancy.clik_step, with
robot_model's chain sums, Gram matrix and manipulability gradient). As numpy calls on 2- and
3-vectors, each piece costs several times its arithmetic in per-call overhead. The classes
around them (validation, state, flags, dropout and hold logic) stay plain Python, and the same
kernels serve the batch simulator, the ROS nodes and the tests (one code path: a lockstep run
equals the batch). The batch runs many steps in one call, loop.run_steps, which calls these
same kernels in the nodes' order (test_loop: bit for bit equal to stepping the pieces). A kernel's docstring holds its equations; the tests check each kernel
against a reference written the plain way (numpy matrix forms, scipy's sosfilt).

Options, each on purpose:
- cache=True: compiled once per machine into __pycache__ (or numba's user cache dir where the
  package directory is read-only, e.g. a colcon install) and loaded from there afterwards:
  seconds of compilation the first time, a fraction of a second (numba's import and the cache)
  later (bench/RESULTS.md, "Compiled kernels: compilation and cache").
- no fastmath: IEEE arithmetic, no reassociation or FMA contraction, so the kernels compute
  the same equations as the numpy forms to rounding (and are deterministic run to run).
- error_model="numpy": a division by zero gives inf/nan as numpy does, not an exception.
NUMBA_DISABLE_JIT=1 runs the same functions as plain Python (slow; for debugging).
"""
from __future__ import annotations

import copy

from numba import njit


def kernel(func):
    """njit(cache=True, error_model="numpy") - see the module docstring."""
    return njit(cache=True, error_model="numpy")(func)


def warm_up(piece, method: str, *args) -> None:
    """piece.method(*args) on a deep copy of piece: its kernels are compiled (or loaded from the
    cache) now, for the argument types of a real call, and not at the first message of a node
    that must answer within a control period (bench/RESULTS.md, "Start-up stalls of a free-run
    run")."""
    getattr(copy.deepcopy(piece), method)(*args)
