"""Simulated wrist F/T sensor (Fig. 4's force sensor): the raw 6-axis wrench in `ft_sensor`.

The frame is attached to the last link, rotated by the tool angle phi = sum(q) about z from
`base_link`. The planar contact gives an in-plane force only: raw = [R(phi)^T f_tool, 0, 0, 0, 0]
+ the tool's weight (avic_control.tool_load, robot.tool) + bias + noise, force channels
saturated at +-rated_force_N. The paper names no sensor; this
model feeds `avic_control.ft_processing.WrenchProcessor` exactly like a real one would. The
arithmetic of a sample is the compiled kernel `sensor_sample` (avic_control.jit); the noise is
drawn in FtSensorModel.measure.
"""
from __future__ import annotations

import math

import numpy as np

from avic_control.jit import kernel
from avic_control.tool_load import NO_TOOL, ToolLoad, weight_at

NOISE_BLOCK = 1024  # samples' worth of noise drawn per generator call (the same stream, fewer calls)


@kernel
def sensor_sample(f_tool, tool_angle, bias, weight, noise, i, rated_force_N, raw):
    """One raw sample, written into raw (6,):

        raw = clip(bias + [R(phi)^T f_tool, 0, 0, 0, 0] + weight + [noise[i:i + 3], 0, 0, 0])

    R(phi)^T f_tool = (c fx + s fy, -s fx + c fy) for f_tool (2,) in base_link; weight: the
    tool's weight at phi (ToolLoad.wrench, a 6-tuple), whose Fz, Tx, Ty are zero in the plane
    and are not added; noise: the drawn block, already scaled by the noise std; clip: the force
    channels to +-rated_force_N, max then min as np.clip. Summed in this order per channel.
    """
    c, s = math.cos(tool_angle), math.sin(tool_angle)
    fx, fy = f_tool[0], f_tool[1]
    hi = rated_force_N
    lo = -hi
    raw[0] = min(max((bias[0] + (c * fx + s * fy)) + weight[0] + noise[i], lo), hi)
    raw[1] = min(max((bias[1] + (-s * fx + c * fy)) + weight[1] + noise[i + 1], lo), hi)
    raw[2] = min(max(bias[2] + noise[i + 2], lo), hi)
    raw[3] = bias[3]
    raw[4] = bias[4]
    raw[5] = bias[5] + weight[5]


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
        bias = np.array(bias, dtype=float)   # its own, writable: the kernel's one specialisation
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
        self._noise = np.empty(0)  # the drawn block times noise_std_N, used from _next on
        self._next = 0

    def measure(self, f_tool, tool_angle: float) -> np.ndarray:
        """One raw sample (a new array) for the force on the tool f_tool (2,) (base frame) at
        tool angle phi: `sensor_sample` on the next three draws of the noise stream."""
        i = self._next
        if i == self._noise.size:
            self._noise, i = self.noise_std_N * self._rng.standard_normal(3 * NOISE_BLOCK), 0
        self._next = i + 3
        weight = weight_at(self.tool, tool_angle)
        raw = np.empty(6)
        sensor_sample(np.asarray(f_tool, dtype=float), float(tool_angle), self.bias, weight, self._noise, i,
                      self.rated_force_N, raw)
        return raw

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of the sensor: (bias, noise block, next index, rated_force_N,
        tool parameters, has tool), sensor_sample's arguments, the block by reference (NO_TOOL's
        parameters without a tool). The run draws no noise: it stops where the block ends."""
        tool = NO_TOOL if self.tool is None else self.tool.parameters
        return self.bias, self._noise, self._next, self.rated_force_N, tool, self.tool is not None

    def absorb_compiled(self, next_index: int) -> None:
        """After loop.run_steps: its samples took the block's draws up to next_index (the index it
        returned), as that many measure() calls would have."""
        self._next = next_index
