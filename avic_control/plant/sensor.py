"""Simulated wrist F/T sensor (Fig. 4's force sensor): the raw 6-axis wrench in `ft_sensor`.

The frame is attached to the last link, rotated by the tool angle phi = sum(q) about z from
`base_link`. The planar contact gives an in-plane force only: raw = [R(phi)^T f_tool, 0, 0, 0, 0]
+ the tool's weight (avic_control.tool_load, robot.tool) + bias + noise, force channels
saturated at +-rated_force_N. The paper names no sensor; this
model feeds `avic_control.ft_processing.WrenchProcessor` exactly like a real one would.
"""
from __future__ import annotations

import math

import numpy as np

from avic_control.tool_load import ToolLoad

NOISE_BLOCK = 1024  # samples' worth of noise drawn per generator call (the same stream, fewer calls)


class FtSensorModel:
    """Raw wrench [Fx, Fy, Fz, Tx, Ty, Tz] (N, N m) in `ft_sensor`.

    Gaussian noise of std noise_std_N goes on the three force channels (the torque channels
    carry only their bias and the tool weight's moment: the contact model has no moment and
    noise_std_N is a force). The
    noise comes from numpy's default_rng(seed), three draws per sample, so the same seed and
    the same sequence of calls give the identical sequence in a batch run and a ROS run. The
    draws are taken NOISE_BLOCK samples at a time: standard_normal(3 N) is the same stream as
    N calls of standard_normal(3), at a fraction of the per-call cost.
    """

    def __init__(self, noise_std_N: float, bias, seed: int, rated_force_N: float, tool: ToolLoad | None = None):
        bias = np.asarray(bias, dtype=float)
        if bias.shape != (6,):
            raise ValueError(f"bias must have 6 entries [Fx, Fy, Fz, Tx, Ty, Tz], got {bias.size}")
        if not noise_std_N >= 0:
            raise ValueError(f"noise_std_N must be >= 0, got {noise_std_N}")
        if not rated_force_N > 0:
            raise ValueError(f"rated_force_N must be > 0, got {rated_force_N}")
        self.noise_std_N = float(noise_std_N)
        self.bias = bias
        self.seed = int(seed)
        self.rated_force_N = float(rated_force_N)
        self.tool = tool
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []  # the drawn block, used from _next on
        self._next = 0

    def measure(self, f_tool, tool_angle: float) -> np.ndarray:
        """One raw sample for the force on the tool f_tool (2,) (base frame) at tool angle phi.

        raw = bias + [R(phi)^T f_tool, 0, 0, 0, 0] + tool weight + noise, force channels clipped
        to the rated range; in floats (one numpy array is made, for the result).
        """
        c, s = math.cos(tool_angle), math.sin(tool_angle)
        fx, fy = float(f_tool[0]), float(f_tool[1])
        b0, b1, b2, b3, b4, b5 = self.bias.tolist()
        i = self._next
        if i == len(self._noise):
            self._noise, i = self._rng.standard_normal(3 * NOISE_BLOCK).tolist(), 0
        n0, n1, n2 = self._noise[i:i + 3]
        self._next = i + 3
        std, hi = self.noise_std_N, self.rated_force_N
        lo = -hi
        g0 = g1 = g5 = 0.0
        if self.tool is not None:
            g0, g1, _, _, _, g5 = self.tool.wrench(tool_angle)
        # R(phi)^T f_tool on (Fx, Fy), the tool's weight, then the noise, then the clip (np.clip's max-then-min).
        return np.array([min(max((b0 + (c * fx + s * fy)) + g0 + std * n0, lo), hi),
                         min(max((b1 + (-s * fx + c * fy)) + g1 + std * n1, lo), hi),
                         min(max(b2 + std * n2, lo), hi), b3, b4, b5 + g5])
