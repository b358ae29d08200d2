"""F/T signal chain (Fig. 4): raw sensor wrench -> base-frame wrench for the controllers.

Pure and shared: the ROS `ft_sensor_driver` node and the batch simulator run the same
object, so both see the same filtered f_tool. Per sample: subtract the bias (tare), flag
saturation, rotate from `ft_sensor` to `base_link` by the tool angle, low-pass with a
Butterworth filter. The paper gives no filter; the cutoff is a scenario parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt_zi

SATURATION_FRACTION = 0.98  # |raw force| at or above this fraction of the rated range is flagged


@dataclass
class WrenchStatus:
    """Status of the latest sample: `saturated` and `dropout` flags; `samples` received so far."""

    saturated: bool = False
    dropout: bool = False
    samples: int = 0


class WrenchProcessor:
    """Bias removal, saturation/dropout detection, frame rotation and Butterworth low-pass.

    The filter is scipy's `butter(order, cutoff_hz, fs=sample_rate_hz, output='sos')`, designed
    once and stepped here per sample in transposed direct form II on all six channels. Its whole
    state is the vector `state` (n_sections x 2 x 6, flattened), so a simulator can copy it for
    a snapshot or perturb it for a linearisation. The first sample (and the first after a tare
    or a time gap) sets the state to the steady state of that input, so a constant wrench
    passes with no transient.

    Dropout: a gap between sample times above dropout_timeout_s (default: five sample periods)
    flags the sample and restarts the filter on it; a non-finite sample is flagged and skipped,
    the previous output is held.
    """

    def __init__(self, cutoff_hz: float, sample_rate_hz: float, order: int = 2, *,
                 rated_force_N: float, dropout_timeout_s: float | None = None):
        if not 0 < cutoff_hz < sample_rate_hz / 2:
            raise ValueError(f"cutoff_hz must lie in (0, {sample_rate_hz / 2}) (Nyquist), "
                             f"got {cutoff_hz}")
        if not rated_force_N > 0:
            raise ValueError(f"rated_force_N must be > 0, got {rated_force_N}")
        self.cutoff_hz = float(cutoff_hz)
        self.sample_rate_hz = float(sample_rate_hz)
        self.rated_force_N = float(rated_force_N)
        self.dropout_timeout_s = (5.0 / sample_rate_hz if dropout_timeout_s is None
                                  else float(dropout_timeout_s))
        self.sos = butter(int(order), self.cutoff_hz, fs=self.sample_rate_hz, output="sos")
        self._zi = sosfilt_zi(self.sos)  # (n_sections, 2) steady state for a unit input
        self._coef = [tuple(float(c) for c in sec) for sec in self.sos]
        self._zi_floats = self._zi.tolist()
        self.state = np.zeros(self._zi.size * 6)
        self.bias = np.zeros(6)
        self.status = WrenchStatus()
        self._last_t: float | None = None
        self._restart = True
        self._output = [0.0] * 6  # the last output, floats

    def tare(self, samples) -> np.ndarray:
        """~/tare: the mean of the given recent raw samples (N x 6) becomes the bias."""
        samples = np.asarray(samples, dtype=float)
        if samples.ndim != 2 or samples.shape[1] != 6 or samples.shape[0] == 0:
            raise ValueError(f"tare needs an (N, 6) array of raw samples, got {samples.shape}")
        if not np.all(np.isfinite(samples)):
            raise ValueError("tare samples must be finite")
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
