"""F/T signal chain (Fig. 4): raw sensor wrench -> base-frame wrench for the controllers.

Pure and shared: the ROS `ft_sensor_driver` node and the batch simulator run the same
object, so both see the same filtered f_tool. Per sample: subtract the bias (tare) and the
tool's expected weight (gravity compensation, avic_control.tool_load), flag saturation, rotate
from `ft_sensor` to `base_link` by the tool angle, low-pass with a Butterworth filter. The
paper gives no filter; the cutoff is a scenario parameter. The per-sample arithmetic is one
compiled kernel, `filter_step` (avic_control.jit); the flags and the dropout bookkeeping stay in
WrenchProcessor.process.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avic_control.jit import kernel
from avic_control.tool_load import NO_TOOL, ToolLoad, weight_at

SATURATION_FRACTION = 0.98  # |raw force| at or above this fraction of the rated range is flagged


def butter_lowpass_sos(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    """Digital Butterworth low-pass as second-order sections, (ceil(order / 2), 6).

    The same matrix as scipy's `butter(order, cutoff_hz, fs=sample_rate_hz, output='sos')`
    (to rounding; test_ft_processing checks it against scipy), in closed form, so that a node
    does not pay scipy.signal's import (0.65-0.8 s here) for it. Bilinear transform with
    prewarping: with K = tan(pi fc / fs), the analog prototype pole q_m = -exp(j pi m / (2N))
    (m = -N+1, -N+3, ..., N-1), scaled to the prewarped cutoff, maps to z = (1 + K q) / (1 - K q).
    A conjugate pair at angle phi = pi m / (2N) gives the denominator 1 + a1 z^-1 + a2 z^-2 with
    D = 1 + 2 K cos(phi) + K^2, a1 = -2 (1 - K^2) / D, a2 = (1 - 2 K cos(phi) + K^2) / D; the
    real pole of an odd order (phi = 0) gives a1 = -(1 - K) / (1 + K). Every zero is at z = -1.

    Arrangement (scipy's zpk2sos, pairing 'nearest'): sections are filled from the last to the
    first in order of their poles' distance to the unit circle, nearest first. An odd order's
    real pole (the farthest) takes the first section, with an extra pole at 0; the extra zero
    at 0 that comes with it goes to the first section filled whose pole is nearer to 0 than to
    -1 (Re p > -1/2), else to the real pole's. Numerators are [1, 2, 1] (zeros -1, -1) or
    [1, 1, 0] (zeros -1, 0); the whole gain, K^N / (prod D * (1 + K if N is odd)) (DC gain 1),
    multiplies the first section's.
    """
    if isinstance(order, bool) or int(order) != order or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    order = int(order)
    if not 0 < cutoff_hz < sample_rate_hz / 2:
        raise ValueError(f"cutoff_hz must lie in (0, {sample_rate_hz / 2}) (Nyquist), got {cutoff_hz}")
    k_w = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    # Conjugate pairs (m = N-1, N-3, ... > 0): from the pole closest to the unit circle (the
    # last section) to the farthest (the first complex one).
    pairs = []  # (a1, a2, Re p) in the order the sections are filled, last section first
    gain = k_w ** order
    for m in range(order - 1, 0, -2):
        cos_phi = math.cos(math.pi * m / (2 * order))
        d = 1.0 + 2.0 * k_w * cos_phi + k_w * k_w
        a1 = -2.0 * (1.0 - k_w * k_w) / d
        pairs.append((a1, (1.0 - 2.0 * k_w * cos_phi + k_w * k_w) / d, -a1 / 2.0))
        gain /= d
    rows = []  # last section first
    zero_at_origin = order % 2 == 1  # the extra zero at 0 still to place
    for a1, a2, re_p in pairs:
        if zero_at_origin and re_p > -0.5:  # |p|^2 = a2 < |p + 1|^2 = a2 + 2 Re p + 1
            rows.append([1.0, 1.0, 0.0, 1.0, a1, a2])
            zero_at_origin = False
        else:
            rows.append([1.0, 2.0, 1.0, 1.0, a1, a2])
    if order % 2 == 1:
        gain /= 1.0 + k_w
        a1 = -(1.0 - k_w) / (1.0 + k_w)
        rows.append([1.0, 1.0, 0.0, 1.0, a1, 0.0] if zero_at_origin else [1.0, 2.0, 1.0, 1.0, a1, 0.0])
    sos = np.array(rows[::-1])
    sos[0, :3] *= gain
    return sos


def sos_steady_state(sos: np.ndarray) -> np.ndarray:
    """Transposed direct form II state (n_sections, 2) of each section for a unit step input
    held forever: scipy's `sosfilt_zi(sos)`. A section with input u and DC gain
    g = sum(b) / sum(a) (a0 = 1) rests at z1 = (b1 + b2 - (a1 + a2) g) u, z2 = (b2 - a2 g) u;
    the input of section i is the product of the DC gains before it.
    """
    sos = np.asarray(sos, dtype=float)
    zi = np.empty((sos.shape[0], 2))
    scale = 1.0
    for i, (b0, b1, b2, a0, a1, a2) in enumerate(sos):
        b0, b1, b2, a1, a2 = b0 / a0, b1 / a0, b2 / a0, a1 / a0, a2 / a0
        g = (b0 + b1 + b2) / (1.0 + a1 + a2)
        zi[i] = scale * (b1 + b2 - (a1 + a2) * g), scale * (b2 - a2 * g)
        scale *= g
    return zi


@kernel
def sample_check(raw, tool_angle, rated_force_N):
    """(finite, saturated) of a raw sample: every entry and phi finite; |F_x|, |F_y| or |F_z| at
    or above SATURATION_FRACTION of the rated range."""
    finite = math.isfinite(tool_angle)
    for v in raw:
        finite = finite and math.isfinite(v)
    saturated = max(abs(raw[0]), abs(raw[1]), abs(raw[2])) >= SATURATION_FRACTION * rated_force_N
    return finite, saturated


@kernel
def filter_step(raw, bias, weight, tool_angle, sos, zi, restart, z, y):
    """One sample through the chain on all six channels: y (6,) and the state z are written.

    raw, bias (6,); weight: the tool's weight at the tool angle phi (ToolLoad.wrench, a 6-tuple);
    sos (n, 6) with a0 = 1, zi = sos_steady_state(sos) (n, 2); z (12 n,) the filter state
    (WrenchProcessor.state), updated in place. In order:

        w = raw - bias - weight                                 (tare, gravity compensation)
        x = [R(phi) w[:3], R(phi) w[3:]],  R(phi) = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        restart: z[12 i + 6 m + k] = zi[i, m] x[k]              (steady state of x, no transient)
        section i = 0 .. n-1, x -> y, in transposed direct form II per channel k:
            y = b0 x + z1,  z1 <- b1 x - a1 y + z2,  z2 <- b2 x - a2 y,  then x = y

    with z1 = z[12 i:12 i + 6] and z2 = z[12 i + 6:12 i + 12], section i's two delays (a
    channel's delays are those of scipy's sosfilt along axis 0: z.reshape(n, 2, 6)).
    """
    c, s = math.cos(tool_angle), math.sin(tool_angle)
    w0 = raw[0] - bias[0] - weight[0]
    w1 = raw[1] - bias[1] - weight[1]
    w3 = raw[3] - bias[3] - weight[3]
    w4 = raw[4] - bias[4] - weight[4]
    y[0] = c * w0 - s * w1
    y[1] = s * w0 + c * w1
    y[2] = raw[2] - bias[2] - weight[2]
    y[3] = c * w3 - s * w4
    y[4] = s * w3 + c * w4
    y[5] = raw[5] - bias[5] - weight[5]
    if restart:
        for i in range(zi.shape[0]):
            for m in range(2):
                for k in range(6):
                    z[12 * i + 6 * m + k] = zi[i, m] * y[k]
    for i in range(sos.shape[0]):
        b0, b1, b2, a1, a2 = sos[i, 0], sos[i, 1], sos[i, 2], sos[i, 4], sos[i, 5]
        for k in range(6):
            x = y[k]
            y[k] = b0 * x + z[12 * i + k]
            z[12 * i + k] = b1 * x - a1 * y[k] + z[12 * i + 6 + k]
            z[12 * i + 6 + k] = b2 * x - a2 * y[k]


@dataclass
class WrenchStatus:
    """Status of the latest sample: `saturated` and `dropout` flags; `samples` received so far."""

    saturated: bool = False
    dropout: bool = False
    samples: int = 0


class WrenchProcessor:
    """Bias and tool-weight removal, saturation/dropout detection, frame rotation, low-pass.

    tool: the tool's weight to remove from each sample at its tool angle (None: none). The
    bias is then what is left of a sample once the contact force and the expected weight are
    gone, so a tare taken at one pose stays right at every other.

    The filter is scipy's `butter(order, cutoff_hz, fs=1 / period_s, output='sos')` (the same
    matrix from `butter_lowpass_sos`, without scipy), designed once and stepped per sample in
    transposed direct form II on all six channels (`filter_step`). Its whole state is the vector
    `state` (n_sections x 2 x 6, flattened), so a simulator can copy it for a snapshot or perturb
    it for a linearisation. The first sample (and the first after a tare or a time gap) sets the
    state to the steady state of that input (`sos_steady_state`, scipy's `sosfilt_zi`), so a
    constant wrench passes with no transient.

    Dropout: a gap between sample times above dropout_timeout_s (default: five sample periods)
    flags the sample and restarts the filter on it; a non-finite sample is flagged and skipped,
    the previous output is held.
    """

    def __init__(self, cutoff_hz: float, period_s: float, order: int = 2, *,
                 rated_force_N: float, dropout_timeout_s: float | None = None, tool: ToolLoad | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if not rated_force_N > 0:
            raise ValueError(f"rated_force_N must be > 0, got {rated_force_N}")
        self.cutoff_hz = float(cutoff_hz)
        self.period_s = float(period_s)
        self.rated_force_N = float(rated_force_N)
        self.tool = tool
        self.dropout_timeout_s = (5.0 * period_s if dropout_timeout_s is None
                                  else float(dropout_timeout_s))
        self.sos = butter_lowpass_sos(order, self.cutoff_hz, 1.0 / self.period_s)
        self._zi = sos_steady_state(self.sos)  # (n_sections, 2) steady state for a unit input
        self.state = np.zeros(self._zi.size * 6)
        self.bias = np.zeros(6)
        self.status = WrenchStatus()
        self._last_t: float | None = None
        self._restart = True
        self._output = np.zeros(6)  # the last output

    def tare(self, samples, tool_angles) -> np.ndarray:
        """~/tare: the mean of the given recent raw samples (N x 6), each less the tool's weight
        at its tool angle (N,), becomes the bias; the arm is assumed out of contact."""
        samples = np.asarray(samples, dtype=float)
        angles = np.asarray(tool_angles, dtype=float)
        if samples.ndim != 2 or samples.shape[1] != 6 or samples.shape[0] == 0:
            raise ValueError(f"tare needs an (N, 6) array of raw samples, got {samples.shape}")
        if angles.shape != samples.shape[:1]:
            raise ValueError(f"tare needs one tool angle per sample, got {angles.shape} for {samples.shape[0]}")
        if not (np.all(np.isfinite(samples)) and np.all(np.isfinite(angles))):
            raise ValueError("tare samples and tool angles must be finite")
        if self.tool is not None:
            samples = samples - np.array([self.tool.wrench(phi) for phi in angles.tolist()])
        self.bias = samples.mean(axis=0)
        self._restart = True
        return self.bias

    def reset_tare(self) -> None:
        """~/reset_tare: back to a zero bias."""
        self.bias = np.zeros(6)
        self._restart = True

    def process(self, t: float, raw_wrench, tool_angle: float) -> np.ndarray:
        """Base-frame wrench (6,) for the raw sample taken at time t (s), tool angle phi (rad).

        The flags here, the arithmetic in `filter_step`. `state` is not written: it is replaced
        by a new array, and the result is a new array too.
        """
        raw = np.array(raw_wrench, dtype=float)   # own, writable: filter_step's one specialisation
        if raw.shape != (6,):
            raise ValueError(f"a raw wrench has 6 entries [Fx, Fy, Fz, Tx, Ty, Tz], got shape {raw.shape}")
        status = self.status
        status.samples += 1
        finite, saturated = sample_check(raw, float(tool_angle), self.rated_force_N)
        if not finite:
            status.dropout, status.saturated = True, False
            return self._output.copy()
        gap = self._last_t is not None and t - self._last_t > self.dropout_timeout_s
        status.dropout = bool(gap)
        self._last_t = t
        status.saturated = saturated
        restart = self._restart or status.dropout
        if restart:
            z = np.empty(self._zi.size * 6)
            self._restart = False
        else:
            z = self.state.astype(float)  # a copy, written by filter_step
            if z.shape != (self._zi.size * 6,):
                raise ValueError(f"state must have {self._zi.size * 6} entries, got shape {z.shape}")
        weight = weight_at(self.tool, tool_angle)
        y = np.empty(6)
        filter_step(raw, self.bias, weight, float(tool_angle), self.sos, self._zi, restart, z, y)
        self.state = z
        self._output = y
        return y.copy()

    def compiled_args(self) -> tuple:
        """What loop.run_steps takes of the chain: (bias, sos, zi, state, rated_force_N, tool
        parameters, has tool, restart, last sample time, dropout_timeout_s), the arguments of
        sample_check, filter_step and the dropout test. state by reference (the run writes it in
        place); NO_TOOL's parameters without a tool; the last time inf before a first sample
        (no gap to measure)."""
        tool = NO_TOOL if self.tool is None else self.tool.parameters
        last_t = math.inf if self._last_t is None else self._last_t
        return (self.bias, self.sos, self._zi, self.state, self.rated_force_N, tool, self.tool is not None,
                self._restart, last_t, self.dropout_timeout_s)

    def absorb_compiled(self, samples: int, t: float, saturated: bool, output) -> None:
        """After loop.run_steps took `samples` samples, each finite and without a gap, the last at
        t (s) with the saturation flag `saturated` and the output `output` (6,): the status, the
        time and the held output that as many process() calls would have left."""
        status = self.status
        status.samples += samples
        status.dropout, status.saturated = False, bool(saturated)
        self._last_t, self._restart = float(t), False
        self._output = np.array(output, dtype=float)
