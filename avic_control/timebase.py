"""The time base of avic: stamps are integer nanoseconds end to end (docs/conventions.md).

`seconds` is the one conversion to the float time the pure modules take, so a node and the batch
compute the same t. The control period is an integer `period_ns` inside; `period_ns_of` and
`period_ns_at` are the one derivation of it from the edges' control_period_s (s) and rate_hz (Hz).
`Decimator` thins a stream to a rate by its stamps (the live view, the recorder's /markers, a
composed chain's copies for viewers). `TickGrid` counts the periods a free-run cycle on the wall
clock had no tick in (servo_bridge's skipped cycles, plant_sim's periods_skipped).
"""
from __future__ import annotations

import math
import numbers


def seconds(stamp_ns: int) -> float:
    """Time in s from integer nanoseconds."""
    return stamp_ns / 1e9


def _whole_ns(ns: float) -> int | None:
    """ns rounded, None unless it is within 1e-3 ns of a whole number of ns."""
    return round(ns) if abs(ns - round(ns)) <= 1e-3 else None


def period_ns_of(period_s: float) -> int:
    """A period given in s (control_period_s) as whole integer ns; ValueError unless it is > 0,
    finite and a whole number of ns."""
    if not (isinstance(period_s, numbers.Real) and math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"expected a period > 0 s, got {period_s!r}")
    ns = _whole_ns(period_s * 1e9)
    if ns is None:
        raise ValueError(f"must be a whole number of ns, got {period_s!r}")
    return ns


def period_ns_at(rate_hz: float) -> int:
    """The period of a rate given in Hz (rate_hz, --rate) as whole integer ns, 1e9 / rate_hz;
    ValueError unless the rate is > 0, finite and divides 1e9 into whole ns."""
    if not (isinstance(rate_hz, numbers.Real) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate: expected a rate > 0 Hz, got {rate_hz!r}")
    ns = _whole_ns(1e9 / rate_hz)
    if ns is None:
        raise ValueError(f"rate {rate_hz:g} Hz: its period {1e9 / rate_hz:,.3f} ns is not a whole number of ns "
                         "(a rate that divides 1e9: 1000, 500, 250, 200, ...)")
    return ns


class Decimator:
    """At most one message per slot of period_ns (0: every message)."""

    def __init__(self, rate_hz: float):
        if not rate_hz >= 0:
            raise ValueError(f"rate must be >= 0 Hz, got {rate_hz}")
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._slot = None

    def due(self, ns: int) -> bool:
        """True if a message at ns (stamp or arrival, ns) is the first of its slot."""
        if not self.period_ns:
            return True
        slot = ns // self.period_ns
        if slot == self._slot:
            return False
        self._slot = slot
        return True


class TickGrid:
    """The grid of a period from a free-run cycle's first tick on: the slots of it in which no
    tick came (the process ran late past them; a pacer that runs late skips what it missed),
    counted on from `skipped` (what the cycle skipped before this grid)."""

    def __init__(self, period_s: float, skipped: int = 0):
        self.period_s = period_s
        self.skipped = self._before = skipped
        self._t0: float | None = None
        self._ticks = 0

    def tick(self, now: float) -> int:
        """A tick at `now` (monotonic s): the slots skipped so far, those before the grid
        included."""
        if self._t0 is None:
            self._t0 = now
        self.skipped = max(self.skipped,
                           self._before + round((now - self._t0) / self.period_s) - self._ticks)
        self._ticks += 1
        return self.skipped
