"""The one decorator of the simulator's compiled kernels (numba, nopython mode).

The plant's physics substep runs 10 000 times per simulated second. As numpy calls on
3-vectors it costs ~25 us, nearly all of it per-call overhead (~12 us as plain-Python floats);
compiled, the whole control period (10 substeps) takes ~3 us, plus ~2 us of call dispatch.
Only the plant's arithmetic is compiled - the models' constructors, validation and every
non-hot method stay plain Python and numpy - and the same kernels serve the batch simulator,
the ROS plant_sim node and the tests (one code path).

Options, each on purpose:
- cache=True: compiled once per machine into __pycache__ (or numba's user cache dir where the
  package directory is read-only, e.g. a colcon install) and loaded from there afterwards:
  ~2-3 s of compilation the first time, ~0.3 s (numba's import and the cache) later.
- no fastmath: IEEE arithmetic, no reassociation or FMA contraction, so the kernels compute
  the same equations as the numpy forms to rounding (and are deterministic run to run).
- error_model="numpy": a division by zero gives inf/nan as numpy does, not an exception.
NUMBA_DISABLE_JIT=1 runs the same functions as plain Python (slow; for debugging).
"""
from __future__ import annotations

from numba import njit


def kernel(func):
    """njit(cache=True, error_model="numpy") - see the module docstring."""
    return njit(cache=True, error_model="numpy")(func)
