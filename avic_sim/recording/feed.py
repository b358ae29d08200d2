"""MessageFeed: messages taken on the publisher's thread without blocking, then encoded and
written on a thread of their own: the recording in a composed chain's process
(avic_sim.nodes.recorder, fed by avic_ros.intra_process's tap with the objects the nodes built).

`offer(topic, message, time_ns)` (any thread) appends to a bounded queue; with `limit`
messages waiting, the message is not taken but counted (`overflow`, {topic: count}), so a
writer that falls behind costs the publisher nothing and what it lost is known; a message that
`write` refuses (returns False: a writer's own full buffer) is counted there too. With
`hold_at` (a publisher with no deadline: a lockstep run), offer() waits instead while that
many are queued, until half of them are written (HOLD_S at most), so the queue, and what a
kill loses, stays that short.

The feed's thread runs `on_start()` (e.g. its scheduling), then takes the messages in order:
`write(topic, encode(topic, message), time_ns)`. It lets other threads have the interpreter
lock every YIELD_EVERY messages (a control cycle waiting for it would otherwise wait up to the
interpreter's 5 ms switch interval), less often while it is behind the publishers (BEHIND: a
chain that holds the lock all the time, a lockstep run, would otherwise leave it a few
messages every 5 ms). With the queue empty it waits for a message on a `wake_on` topic (a
step's command: it then writes the step while the loop waits for the next) or `drain_s`, and
calls `idle()` (the writer's flush_if_due). `max_lag_ns`: how far behind the publishers it
wrote at most (sampled every YIELD_EVERY messages or more, on the wall clock). An OSError
from encode, write or idle (a full disk, a file that cannot be written) stops it:
`on_error(exc)` once, and from then on nothing is taken. close() writes what is queued, then
ends the thread.

`pump()` is the chain's observers' slot (avic_ros.intra_process: IntraProcessBus.flush, once the
cycle's command is out; servo_bridge's wait for the drives' answer in free-run): the queue is
written there, on the caller's thread, for PUMP_S at most. From the first pump on, the feed's
own thread writes only when no pump came for drain_s, or PUMP_BACKLOG messages wait (hold_at:
half of it): two threads that both run Python pass the interpreter lock to and fro, and the
cycle, waking for its SYNC or its feedback, waited for it (a tenth of the cycles skipped at
1 kHz on an idle 2-core machine, against one in a hundred with the writing in the slot). A pump
that finds the thread writing returns at once.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

QUEUE_LIMIT = 100_000  # messages waiting at most: ~8 s of a 1 kHz chain's dozen messages a step
DRAIN_S = 0.01         # an empty queue is looked at again after this long (wall s)
HOLD_S = 1.0           # hold_at: the longest offer() waits for room (a thread that stalls)
YIELD_EVERY = 4        # messages written between two releases of the GIL (~0.1 ms of work), ...
PUMP_S = 0.0003        # pump(): the longest it writes on the caller's thread (wall s); the rest at the next
PUMP_BACKLOG = 1000    # pumped, the feed's thread writes too once this many wait (the pumps fall behind)
BEHIND = ((100_000_000, 1024), (20_000_000, 64))
"""... or, more than so many ns behind the publishers, this many (~15 ms: the interpreter's 5 ms
switch interval takes it from the thread in between; ~1 ms)."""


class MessageFeed:
    """A bounded queue of published messages and the thread that writes them (module doc)."""

    def __init__(self, topics: Iterable[str], encode: Callable[[str, object], bytes],
                 write: Callable[[str, bytes, int], bool | None], idle: Callable[[], object] = lambda: None,
                 on_error: Callable[[OSError], None] = lambda exc: None, limit: int = QUEUE_LIMIT,
                 drain_s: float = DRAIN_S, hold_at: int | None = None, wake_on: Iterable[str] = (),
                 on_start: Callable[[], object] = lambda: None, name: str = "recording"):
        self.topics = frozenset(topics)
        self.encode, self.write, self.idle, self.on_error, self.on_start = encode, write, idle, on_error, on_start
        self.limit, self.drain_s, self.hold_at = int(limit), drain_s, hold_at
        self._room = threading.Event()   # hold_at: set when the queue is down to half of it
        self.wake_on = frozenset(wake_on)
        self._wake = threading.Event()   # a wake_on message is queued, or close()
        self.overflow: dict[str, int] = {}
        self.max_lag_ns = 0             # the longest a written message waited (from its time_ns), sampled
        self.error: OSError | None = None
        self._queue: deque = deque()
        self._taking = True
        self._pumped_at: float | None = None   # monotonic time of the last pump()
        self._backlog = PUMP_BACKLOG if hold_at is None else max(min(PUMP_BACKLOG, hold_at // 2), 1)
        self._writing = threading.Lock()       # one writer at a time: the pump or the thread
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def offer(self, topic: str, msg, time_ns: int) -> None:
        """Queue msg (published on topic at time_ns), or count it if the queue is full."""
        if not self._taking:
            return
        if self.hold_at is not None and len(self._queue) >= self.hold_at:
            self._room.clear()
            if self._taking and len(self._queue) >= self.hold_at:
                self._wake.set()
                self._room.wait(HOLD_S)
        if len(self._queue) >= self.limit:
            self.overflow[topic] = self.overflow.get(topic, 0) + 1
            return
        self._queue.append((topic, msg, time_ns))
        if (self._pumped_at is None and topic in self.wake_on) or len(self._queue) >= self._backlog:
            self._wake.set()

    def close(self, timeout_s: float | None = None) -> None:
        """Take no more; write what is queued (unless a write failed) and end the thread."""
        self._taking = False
        self._stop.set()
        self._room.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        elif self._thread.ident is None:   # never started: write here
            self._drain()

    def pump(self) -> None:
        """Write what is queued on this thread, for PUMP_S at most (module doc); never waits."""
        self._pumped_at = time.monotonic()
        if self.error is not None or not self._writing.acquire(blocking=False):
            return
        try:
            if self._drain(until=self._pumped_at + PUMP_S):
                self.idle()
        except OSError as exc:
            self._fail(exc)
        finally:
            self._writing.release()

    def _run(self) -> None:
        self.on_start()
        while self._thread_drain() and not self._stop.is_set():
            self._wake.wait(self.drain_s)
            self._wake.clear()
            try:
                self.idle()
            except OSError as exc:
                self._fail(exc)
                return
        if self.error is None:
            with self._writing:
                self._drain()

    def _thread_drain(self) -> bool:
        """The thread's turn: write the queue unless the pumps keep it (module doc)."""
        pumped = self._pumped_at
        if (pumped is not None and time.monotonic() - pumped < self.drain_s
                and len(self._queue) < self._backlog and not self._stop.is_set()):
            return self.error is None
        with self._writing:
            return self._drain()

    def _drain(self, until: float | None = None) -> bool:
        """Write the queued messages (with `until`, a monotonic time: until then, on the caller's
        thread, without yielding the interpreter lock); False once a write failed."""
        queue = self._queue
        due = YIELD_EVERY
        room = -1 if self.hold_at is None else self.hold_at // 2
        while queue and self.error is None:
            if until is not None and time.monotonic() >= until:
                break
            if len(queue) <= room and not self._room.is_set():
                self._room.set()
            topic, msg, time_ns = queue.popleft()
            try:
                if self.write(topic, self.encode(topic, msg), time_ns) is False:
                    self.overflow[topic] = self.overflow.get(topic, 0) + 1
            except OSError as exc:
                self._fail(exc)
            due -= 1
            if not due:
                lag = time.time_ns() - time_ns
                self.max_lag_ns = max(self.max_lag_ns, lag)
                due = next((every for ns, every in BEHIND if lag > ns), YIELD_EVERY)
                if until is None:
                    time.sleep(0)   # the GIL to a thread waiting for it (a control cycle)
        return self.error is None

    def _fail(self, exc: OSError) -> None:
        self._taking = False
        self.error = exc
        self._queue.clear()
        self._room.set()
        self.on_error(exc)
