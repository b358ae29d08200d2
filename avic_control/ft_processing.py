"""F/T signal chain (Fig. 4): raw sensor wrench -> base-frame wrench for the controllers.

Pure and shared: the ROS `ft_sensor_driver` node and the batch simulator run the same
object, so both see the same filtered f_tool. Per sample: subtract the bias (tare) and the
tool's expected weight (gravity compensation, avic_control.tool_load), flag saturation, rotate
from `ft_sensor` to `base_link` by the tool angle, low-pass with a Butterworth filter. The
paper gives no filter; the cutoff is a scenario parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avic_control.tool_load import ToolLoad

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
    matrix from `butter_lowpass_sos`, without scipy), designed once and stepped here per sample
    in transposed direct form II on all six channels. Its whole state is the vector `state`
    (n_sections x 2 x 6, flattened), so a simulator can copy it for a snapshot or perturb it for
    a linearisation. The first sample (and the first after a tare or a time gap) sets the state
    to the steady state of that input (`sos_steady_state`, scipy's `sosfilt_zi`), so a constant
    wrench passes with no transient.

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
        self._coef = [tuple(float(c) for c in sec) for sec in self.sos]
        self._zi_floats = self._zi.tolist()
        self.state = np.zeros(self._zi.size * 6)
        self.bias = np.zeros(6)
        self.status = WrenchStatus()
        self._last_t: float | None = None
        self._restart = True
        self._output = [0.0] * 6  # the last output, floats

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

        In plain floats, channel by channel (numpy's per-call cost on 6-vectors is several times
        the arithmetic); `state` is read once and replaced by one new array, the result is a new
        array too.
        """
        raw = raw_wrench.tolist() if isinstance(raw_wrench, np.ndarray) else [float(v) for v in raw_wrench]
        if len(raw) != 6:
            raise ValueError(f"a raw wrench has 6 entries [Fx, Fy, Fz, Tx, Ty, Tz], got {len(raw)}")
        status = self.status
        status.samples += 1
        if not (all(map(math.isfinite, raw)) and math.isfinite(tool_angle)):
            status.dropout, status.saturated = True, False
            return np.array(self._output)
        gap = self._last_t is not None and t - self._last_t > self.dropout_timeout_s
        status.dropout = bool(gap)
        self._last_t = t
        r0, r1, r2, r3, r4, r5 = raw
        status.saturated = max(abs(r0), abs(r1), abs(r2)) >= SATURATION_FRACTION * self.rated_force_N

        w0, w1, w2, w3, w4, w5 = [r - b for r, b in zip(raw, self.bias.tolist())]
        if self.tool is not None:
            g0, g1, _, _, _, g5 = self.tool.wrench(tool_angle)
            w0, w1, w5 = w0 - g0, w1 - g1, w5 - g5
        c, s = math.cos(tool_angle), math.sin(tool_angle)
        # R(phi) on the force and on the torque.
        x = [c * w0 - s * w1, s * w0 + c * w1, w2, c * w3 - s * w4, s * w3 + c * w4, w5]
        # state[12 i:12 i + 6] and state[12 i + 6:12 i + 12] are section i's two delays.
        if self._restart or status.dropout:
            z = [zij * xk for sec in self._zi_floats for zij in sec for xk in x]
            self._restart = False
        else:
            z = self.state.tolist()
            if len(z) != 12 * len(self._coef):
                raise ValueError(f"state must have {12 * len(self._coef)} entries, got {len(z)}")
        for i, (b0, b1, b2, _, a1, a2) in enumerate(self._coef):
            z1, z2 = z[12 * i:12 * i + 6], z[12 * i + 6:12 * i + 12]
            y = [b0 * xk + z1k for xk, z1k in zip(x, z1)]
            z[12 * i:12 * i + 6] = [b1 * xk - a1 * yk + z2k for xk, yk, z2k in zip(x, y, z2)]
            z[12 * i + 6:12 * i + 12] = [b2 * xk - a2 * yk for xk, yk in zip(x, y)]
            x = y
        self.state = np.array(z)
        self._output = x
        return np.array(x)
