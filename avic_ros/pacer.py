"""Cycles paced by the spin loop itself: a callback every period of the wall clock (monotonic),
called by the loop that spins the process's executor between its events (runtime, through
rclpy_workarounds.spin_until), in place of an rclpy timer on the wall clock.

An EventsExecutor timer fires from the executor's timer thread: it wakes, hands the event to
the spinning thread, waits for that thread to call the timer and wakes again to arm the next
expiry, ~3 context switches a period; on the project's VM a 1 kHz timer in an otherwise empty
process cost ~130 us of CPU a tick, a spin that sleeps to the deadline itself ~60 us
(bench/RESULTS.md, "A control cycle paced by the spin loop"). A paced callback keeps the
period's grid: one that ran late is next due at the first slot of the grid after now (the
slots missed are skipped, as a timer skips them), and it runs on the spinning thread, between
two of the executor's events, never inside one.

`PACER` is the process's: `driven` while such a loop spins, so that a node asks for a paced
callback only where one will be called (AvicNode.every; else it takes an rclpy timer).
No ROS import: the loop that calls it is the caller's.
"""
from __future__ import annotations

import time
from collections.abc import Callable


class Paced:
    """One paced callback (Pacer.every); cancel() ends it."""

    def __init__(self, pacer: "Pacer", period_s: float, callback: Callable[[], object]):
        if not period_s > 0:
            raise ValueError(f"a paced period must be > 0 s, got {period_s}")
        self.pacer, self.period_s, self.callback = pacer, float(period_s), callback
        self.due = time.monotonic() + self.period_s

    def cancel(self) -> None:
        if self in self.pacer.entries:
            self.pacer.entries.remove(self)


class Pacer:
    """The paced callbacks of one spin loop (module doc)."""

    def __init__(self) -> None:
        self.entries: list[Paced] = []
        self.driven = False

    def every(self, period_s: float, callback: Callable[[], object]) -> Paced:
        """callback() every period_s from now on (the first one period_s from now)."""
        entry = Paced(self, period_s, callback)
        self.entries.append(entry)
        return entry

    def wait_s(self, longest: float) -> float:
        """How long the loop may wait for events before the next callback is due: at most
        `longest`, 0 when one is due."""
        if not self.entries:
            return longest
        return max(min(longest, min(e.due for e in self.entries) - time.monotonic()), 0.0)

    def run_due(self) -> None:
        """Call every callback that is due, each once, in the order they were asked for; a raise
        goes to the loop's caller (as a timer callback's out of spin)."""
        for entry in list(self.entries):
            now = time.monotonic()
            if now < entry.due or entry not in self.entries:
                continue
            entry.due += entry.period_s * ((now - entry.due) // entry.period_s + 1)
            entry.callback()


PACER = Pacer()
"""The process's pacer (module doc)."""
