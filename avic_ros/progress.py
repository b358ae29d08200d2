"""What a long run says while it goes: its progress about once a second; no ROS import.

`run_line` is the one wording of a run's progress, wherever it runs: `avic sim` (the batch
loop), the graph's owner of the steps (plant_sim, servo_bridge: a timer at PROGRESS_S of wall
time, never the control cycle) and scripts/graph.sh, which relays those lines and draws them as
a bar on a terminal. `Progress` is the command line's: tqdm's bar when stderr is a terminal,
else plain lines at most every PROGRESS_S (a log, CI), and its last line always.
"""
from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator
from typing import Callable, TextIO

from tqdm import tqdm

PROGRESS_S = 1.0
"""Wall time between two progress lines."""
PHASE_S = 3.0
"""Wall time between two lines of a phase that has no count of its own (phase)."""


def run_line(done_s: float, total_s: float | None, wall_s: float, paced: bool = True) -> str:
    """`simulated 1.000 / 3.000 s (33 %), 0.15x real time`: the run's time reached of its
    total (None: no end), and its real-time factor (run time per wall second) if `paced`, a run
    not tied to the wall clock (lockstep, batch); a wall-clock run says `ran` and no factor."""
    verb = "simulated" if paced else "ran"
    of = f" / {total_s:.3f} s ({100 * done_s / total_s:.0f} %)" if total_s else " s"
    rate = f", {done_s / wall_s:.2f}x real time" if paced and wall_s > 0 else ""
    return f"{verb} {done_s:.3f}{of}{rate}"


def process_age_s() -> float | None:
    """Wall seconds since this process started (Linux /proc), None where that is unknown."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rpartition(")")[2].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


@contextlib.contextmanager
def phase(desc: str, what: str, enabled: bool = True, stream: TextIO | None = None,
          interval_s: float = PHASE_S) -> Iterator[None]:
    """`desc: what` on stderr, then `desc: what, 3 s` every interval_s (a thread of its own) until
    the block ends: a step that takes a while and has no count of its own (drawing figures).
    enabled False: nothing."""
    if not enabled:
        yield
        return
    stream = sys.stderr if stream is None else stream
    print(f"{desc}: {what}", file=stream, flush=True)
    start, done = time.monotonic(), threading.Event()

    def beat() -> None:
        while not done.wait(interval_s):
            print(f"{desc}: {what}, {time.monotonic() - start:.0f} s", file=stream, flush=True)

    thread = threading.Thread(target=beat, name="phase", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def terminal(stream: TextIO) -> bool:
    return hasattr(stream, "isatty") and stream.isatty()


class Progress:
    """A command's progress on `stream` (stderr), `total` units of work. On a terminal tqdm's
    bar (shown after `delay_s`, redrawn at most every half second, `postfix(n, wall_s)` beside
    it); elsewhere a line `desc: line(n, wall_s)` at most every `interval_s` once `delay_s` has
    passed, and at close the last one (unless nothing was done or that very line is out);
    heartbeat: those lines come from a thread of its own too, for a caller that waits between
    updates (a sweep waiting for its points). enabled False: nothing. A context manager;
    update(k) adds k units, set(n) sets them."""

    def __init__(self, desc: str, total: float, unit: str = "it", line: Callable[[float, float], str] | None = None,
                 postfix: Callable[[float, float], str] | None = None, enabled: bool = True,
                 stream: TextIO | None = None, interval_s: float = PROGRESS_S, delay_s: float = 0.0,
                 heartbeat: bool = False, clock: Callable[[], float] = time.monotonic):
        self.stream = sys.stderr if stream is None else stream
        self.desc, self.total, self.unit = desc, total, unit
        self.line = line or self.count_line
        self.postfix = postfix
        self.enabled = enabled
        self.interval_s, self.delay_s, self.clock = interval_s, delay_s, clock
        self.start = clock()
        self.n = 0
        self.said = None             # (when, n) of the last plain line
        self.bar = None
        self.lock = threading.Lock()
        self.closed = threading.Event()
        if enabled and terminal(self.stream):
            self.bar = tqdm(total=total, unit=unit, desc=desc, file=self.stream, delay=delay_s, mininterval=0.5,
                            leave=False, dynamic_ncols=True)
        elif enabled and heartbeat:
            threading.Thread(target=self._beat, name="progress", daemon=True).start()

    def _beat(self) -> None:
        while not self.closed.wait(self.interval_s / 4):
            with self.lock:
                self._set(self.n)

    def count_line(self, n: float, wall_s: float) -> str:
        """`3 / 12 points (25 %), 6 s`"""
        done = f"{n:g} / {self.total:g} {self.unit} ({100 * n / self.total:.0f} %)" if self.total else f"{n:g} {self.unit}"
        return f"{done}, {wall_s:.0f} s"

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, k: float = 1) -> None:
        with self.lock:
            self._set(self.n + k)

    def set(self, n: float) -> None:
        with self.lock:
            self._set(n)

    def _set(self, n: float) -> None:
        step, self.n = n - self.n, n
        if not self.enabled:
            return
        now = self.clock()
        if self.bar is not None:
            if self.postfix is not None:
                self.bar.set_postfix_str(self.postfix(n, now - self.start), refresh=False)
            self.bar.update(step)
        elif now - self.start >= self.delay_s and (self.said is None or now - self.said[0] >= self.interval_s):
            self.say(now)

    def say(self, now: float) -> None:
        self.said = (now, self.n)
        print(f"{self.desc}: {self.line(self.n, now - self.start)}", file=self.stream, flush=True)

    def close(self) -> None:
        self.closed.set()
        with self.lock:
            self._close()

    def _close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.enabled and self.n and (self.said is None or self.said[1] != self.n):
            self.say(self.clock())
        self.enabled = False
