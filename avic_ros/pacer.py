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
`soon(callback)`: on that loop's own thread while paced callbacks run there, callback() once
the loop's turn ends, before it waits again, in place of an executor task (the composed chain's
deliveries after each tick: a task costs the spin loop ~15 us of CPU a period more, its Task
object and an executor round trip; bench/RESULTS.md, "Deliveries without an executor task").
No ROS import: the loop that calls it is the caller's.
"""
from __future__ import annotations

import threading
import time
from collections import deque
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
        self.thread: int | None = None     # the loop's thread (threading.get_ident) while driven
        self.pending: deque = deque()      # soon()'s callbacks

    def soon(self, callback: Callable[[], object]) -> bool:
        """callback() at the end of the loop's turn (run_due), once: True if taken, i.e. asked on
        the loop's thread while a paced callback runs there; else False (the caller posts it to
        the executor)."""
        if not (self.entries and self.driven and threading.get_ident() == self.thread):
            return False
        self.pending.append(callback)
        return True

    def every(self, period_s: float, callback: Callable[[], object]) -> Paced:
        """callback() every period_s from now on (the first one period_s from now)."""
        entry = Paced(self, period_s, callback)
        self.entries.append(entry)
        return entry

    def wait_s(self, longest: float) -> float:
        """How long the loop may wait for events before the next callback is due: at most
        `longest`, 0 when one is due."""
        if self.pending:
            return 0.0
        if not self.entries:
            return longest
        return max(min(longest, min(e.due for e in self.entries) - time.monotonic()), 0.0)

    def run_due(self) -> None:
        """Call every callback that is due, each once, in the order they were asked for, then
        those soon() took (theirs too); a raise goes to the loop's caller (as a timer
        callback's out of spin)."""
        for entry in list(self.entries):
            now = time.monotonic()
            if now < entry.due or entry not in self.entries:
                continue
            entry.due += entry.period_s * ((now - entry.due) // entry.period_s + 1)
            entry.callback()
        while self.pending:
            self.pending.popleft()()


PACER = Pacer()
"""The process's pacer (module doc)."""
