"""replayer: publishes a ReplayPlan (avic_sim/replay.py) into the live graph; `avic replay` runs it.

The recorded CDR bytes go out as they are (`Publisher.publish(bytes)`), each topic with the
type and the reliability and durability it was recorded with (volatile keep-last topics with
depth 1000, so a burst at --rate 0 stays available for retransmission). The schedule runs in
a worker thread: it sleeps to each message's wall time (timed) or waits on a condition that
the raw subscriptions of the --wait-for topics notify from the executor (lockstep); the main
thread spins the node with avic_ros.runtime.run (SIGINT/SIGTERM stop it cleanly:
the worker sees the stop at once, wherever it waits). --out: an MCAP of what was published
and of the --wait-for answers as received (McapRunWriter, the recorder's layout), with the
source's avic_run and avic_run_end records (avic_sim/replay.py: `avic analyze` reads it as
the recorded run) and the replay's own, avic_replay (its options) and avic_replay_end (its
stats).

Start: the worker waits (up to discovery_timeout_s) until every --wait-for topic has a
matched publisher and some replayed topic a matched subscriber, and then until no match has
changed for settle_s (the consumer's side of the matches, which the replayer cannot see,
completes meanwhile): start the consumer first. A replayed topic nobody subscribes to is a
warning; timed, a graph where nobody subscribes to anything is a warning too (replayed
anyway). A --wait-for topic nobody publishes is an error (exit code 1), as is a step
still unanswered after max_resends resends. A corrupt chunk met on the way stops the replay
there, named (CorruptChunkError; exit code 2, bad input).
"""
from __future__ import annotations

import json
import signal
import sys
import threading
import time
import traceback
from datetime import datetime, timezone

from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.task import Future

from avic_ros.lockstep import Resends, StepUnanswered
from avic_ros.messages import message_class
from avic_ros.progress import Progress
from avic_ros.runtime import run
from avic_ros.topics import PUBLISH_DEPTH, stamp_ns
from avic_sim.recording.metadata import RUN_END_METADATA, RUN_METADATA
from avic_sim.recording.reader import CorruptChunkError
from avic_sim.recording.run_clock import RunClock
from avic_sim.recording.schemas import qos_yaml
from avic_sim.recording.writer import McapRunWriter
from avic_sim.replay import Qos, ReplayPlan

PROG = "avic replay"
WAIT_TELL_S = 3.0
"""Wall time between two lines saying what the start of a replay waits for."""
REPLAY_METADATA = "avic_replay"
"""--out's record of the replay's options (source, topics, clock, wait_for, rate, timing, start_time)."""
REPLAY_END_METADATA = "avic_replay_end"
"""--out's record of the replay's stats (JSON: `avic replay --json` but its exit code), written at the end."""


class _Stopped(Exception):
    """The node is being destroyed (SIGINT/SIGTERM): the worker leaves quietly."""


class ReplayFailure(Exception):
    """The replay cannot go on (no consumer, an unanswered step): exit code 1."""


def qos_profile(qos: Qos) -> QoSProfile:
    keep_all = qos.history == "keep_all"
    volatile = qos.durability != "transient_local"
    return QoSProfile(
        history=QoSHistoryPolicy.KEEP_ALL if keep_all else QoSHistoryPolicy.KEEP_LAST,
        depth=max(qos.depth, PUBLISH_DEPTH) if volatile else qos.depth,
        reliability=QoSReliabilityPolicy.BEST_EFFORT if qos.reliability == "best_effort"
        else QoSReliabilityPolicy.RELIABLE,
        durability=QoSDurabilityPolicy.VOLATILE if volatile else QoSDurabilityPolicy.TRANSIENT_LOCAL)


class Replayer(Node):
    def __init__(self, plan: ReplayPlan, progress: bool = True):
        super().__init__("replayer")
        self.plan = plan
        self.progress = progress
        self.finished = Future()
        self.pubs = {topic: self.create_publisher(message_class(type_name), topic, qos_profile(qos))
                     for topic, (type_name, qos) in plan.publishers().items()}
        answer_qos = QoSProfile(depth=PUBLISH_DEPTH, reliability=QoSReliabilityPolicy.RELIABLE,
                                durability=QoSDurabilityPolicy.VOLATILE, history=QoSHistoryPolicy.KEEP_LAST)
        self.answers = {topic: [0, -1] for topic in plan.wait_for}  # topic: [count, newest stamp]
        self.cond = threading.Condition()
        self.subs = {topic: self.create_subscription(message_class(type_name), topic,
                                                     self._on_answer(topic, stamped), answer_qos, raw=True)
                     for topic, (type_name, stamped) in plan.wait_for.items()}
        self.stats = {"complete": False, "stopped": False, "messages": 0, "steps": 0, "resends": 0,
                      "late_s": 0.0, "wall_time_s": 0.0, "topics": {t: 0 for t in self.pubs}, "no_subscriber": []}
        self.writer = self._open_out() if plan.out is not None else None
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._main, name="replay", daemon=True)
        self._worker.start()

    def _open_out(self):
        """--out: an MCAP (the recorder's layout) of the published topics and the answers, with
        the source's avic_run record and the replay's options (avic_replay)."""
        plan = self.plan
        writer = McapRunWriter(plan.out, metadata=plan.run_records.get(RUN_METADATA))
        for topic, (type_name, qos) in plan.publishers().items():
            writer.add_channel(topic, type_name, qos_yaml(qos.reliability, qos.durability, qos.history, qos.depth))
        for topic, (type_name, _) in plan.wait_for.items():
            if topic not in plan.publishers():
                writer.add_channel(topic, type_name, qos_yaml())
        self.clock = RunClock({**{t: ty for t, (ty, _) in plan.wait_for.items()},
                               **{t: ty for t, (ty, _) in plan.publishers().items()}})
        writer.add_metadata(REPLAY_METADATA, {
            "source": str(plan.path), "topics": " ".join(plan.topics), "clock": str(plan.clock),
            "wait_for": " ".join(plan.wait_for), "rate": repr(plan.rate), "timing": plan.timing,
            "start_time": datetime.now(timezone.utc).isoformat(timespec="milliseconds")})
        return writer

    def _close_out(self) -> None:
        with self.cond:  # answers are written under the same lock: none after the close
            writer, self.writer = self.writer, None
        if writer is not None:
            writer.add_metadata(REPLAY_END_METADATA, {"stats": json.dumps(self.stats, sort_keys=True, default=str)})
            writer.close(self.plan.run_records.get(RUN_END_METADATA))

    # --- answers (executor thread) ---------------------------------------------------------
    def _on_answer(self, topic: str, stamped: bool):
        def on_message(data: bytes) -> None:
            with self.cond:
                if self.writer is not None:
                    self.writer.write_serialized(topic, data, self.clock.log_time(topic, data), time.time_ns())
                entry = self.answers[topic]
                entry[0] += 1
                if stamped and len(data) >= 12:
                    entry[1] = max(entry[1], stamp_ns(data))
                self.cond.notify_all()

        return on_message

    # --- worker thread ------------------------------------------------------------------------
    def _main(self) -> None:
        code = 0
        start = None
        try:
            self._discover()
            start = time.monotonic()
            if self.plan.lockstep:
                self._run_lockstep()
            else:
                self._run_timed()
            self.stats["complete"] = True
        except _Stopped:
            self.stats["stopped"] = True
        except (ReplayFailure, StepUnanswered, CorruptChunkError) as exc:
            sys.stderr.write(f"{PROG}: error: {exc}\n")
            code = 2 if isinstance(exc, CorruptChunkError) else 1
        except Exception:  # noqa: BLE001 - reported, exit code 1
            traceback.print_exc()
            code = 1
        if start is not None:
            self.stats["wall_time_s"] = round(time.monotonic() - start, 4)
        self.stats.update(self.plan.stats)
        try:
            self._close_out()
        except Exception:  # noqa: BLE001 - reported, exit code 1
            traceback.print_exc()
            code = 1
        if not self.finished.done():
            self.finished.set_result(code)

    def _sleep(self, seconds: float) -> None:
        if seconds > 0 and self._stop.wait(seconds):
            raise _Stopped

    def _discover(self) -> None:
        """Start once every --wait-for topic has a publisher, some replayed topic a subscriber,
        and no match has changed for settle_s (the consumer's side of the matches, which the
        replayer cannot see, completes meanwhile)."""
        plan = self.plan
        deadline = time.monotonic() + plan.discovery_timeout_s
        last, since = None, time.monotonic()
        said = None                 # when the wait was last told (a line every WAIT_TELL_S)
        while True:
            if self._stop.is_set():
                raise _Stopped
            counts = ([p.get_subscription_count() for p in self.pubs.values()],
                      [s.get_publisher_count() for s in self.subs.values()])
            if counts != last:
                last, since = counts, time.monotonic()
            silent = [t for t, n in zip(self.pubs, counts[0]) if n < 1]
            mute = [t for t, n in zip(self.subs, counts[1]) if n < 1]
            ready = not mute and len(silent) < len(self.pubs)
            if ready and time.monotonic() - since >= plan.settle_s:
                break
            if self.progress and (said is None or time.monotonic() - said >= WAIT_TELL_S):
                said = time.monotonic()
                wanted = [f"a publisher of {', '.join(mute)}"] if mute else []
                wanted += ["a subscriber of a replayed topic"] if len(silent) == len(self.pubs) else []
                sys.stderr.write(f"{PROG}: waiting for {' and '.join(wanted) or 'the matches to settle'} "
                                 f"({time.monotonic() - deadline + plan.discovery_timeout_s:.0f} s of at most "
                                 f"{plan.discovery_timeout_s:g} s)\n")
            if not ready and time.monotonic() >= deadline:
                if mute:
                    raise ReplayFailure(f"nothing publishes {', '.join(mute)} (--wait-for) after "
                                        f"{plan.discovery_timeout_s:g} s: is the consumer running, on this "
                                        "ROS_DOMAIN_ID?")
                if plan.lockstep:
                    raise ReplayFailure(f"nothing subscribes to {', '.join(silent)} after "
                                        f"{plan.discovery_timeout_s:g} s: no step could be answered")
                break
            self._sleep(0.02)
        if silent:
            self.stats["no_subscriber"] = silent
            self.get_logger().warn(f"no subscriber on {', '.join(silent)}; replaying them anyway")

    def _publish(self, topic: str, data: bytes) -> None:
        self.pubs[topic].publish(data)
        if self.writer is not None:  # written by this thread only, closed by it too
            self.writer.write_serialized(topic, data, self.clock.log_time(topic, data), time.time_ns())
        self.stats["topics"][topic] += 1
        self.stats["messages"] += 1

    def _bar(self, unit: str) -> Progress:
        return Progress("avic replay", self.plan.total(), unit=unit, enabled=self.progress)

    def _run_timed(self) -> None:
        t0 = time.monotonic_ns()
        with self._bar("messages") as bar:
            for event in self.plan.schedule():
                if self._stop.is_set():
                    raise _Stopped
                behind = time.monotonic_ns() - (t0 + event.offset_ns)
                if behind < 0:
                    self._sleep(-behind / 1e9)
                else:
                    self.stats["late_s"] = max(self.stats["late_s"], behind / 1e9)
                self._publish(event.topic, event.data)
                if event.topic in self.plan.topics:
                    bar.update(1)
        self.stats["late_s"] = round(self.stats["late_s"], 6)

    def _answered(self, stamp: int, marks: dict) -> bool:
        return all(self._answered_one(topic, stamp, marks) for topic in self.plan.wait_for)

    def _answered_one(self, topic: str, stamp: int, marks: dict) -> bool:
        """A message stamped `stamp` or later on a stamped topic, any new one on another."""
        count, newest = self.answers[topic]
        return newest >= stamp if self.plan.wait_for[topic][1] else count > marks[topic]

    def _unanswered(self, stamp: int, marks: dict, resends: int) -> str:
        late = [t for t in self.plan.wait_for if not self._answered_one(t, stamp, marks)]
        return (f"no answer on {', '.join(late)} to the step stamped {stamp / 1e9:.9f} s after {resends} resends "
                f"({self.plan.resend_timeout_s:g} s each)")

    def _run_lockstep(self) -> None:
        plan = self.plan
        resends = Resends(plan.resend_timeout_s, plan.max_resends)
        t0 = time.monotonic_ns()
        with self._bar("steps") as bar:
            for step in plan.schedule():
                if step.offset_ns:
                    self._sleep((t0 + step.offset_ns - time.monotonic_ns()) / 1e9)
                with self.cond:
                    marks = {t: a[0] for t, a in self.answers.items()}
                resends.sent()
                while True:
                    if self._stop.is_set():
                        raise _Stopped
                    for topic, data in step.messages:
                        self._publish(topic, data)
                    with self.cond:
                        while not self._answered(step.stamp_ns, marks) and not self._stop.is_set():
                            left = resends.left_s()
                            if left <= 0:
                                break
                            self.cond.wait(min(left, 0.1))
                        done = self._answered(step.stamp_ns, marks)
                    if done:
                        break
                    if self._stop.is_set():
                        raise _Stopped
                    resends.take(lambda n: self._unanswered(step.stamp_ns, marks, n))
                    self.stats["resends"] = resends.total
                self.stats["steps"] += 1
                bar.update(1)

    def release(self) -> None:
        """Stop the worker thread (teardown.Releasing; run() calls it before the DDS tear-down)."""
        self._stop.set()
        with self.cond:
            self.cond.notify_all()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)


def replay(plan: ReplayPlan, progress: bool = True, args=None) -> tuple[int, dict]:
    """Run a replay in this process (rclpy initialised and shut down here): (exit code, stats).

    The ROS environment (domain id, loopback profile) must be set before: avic_ros.env."""
    made: list[Replayer] = []

    def factory() -> Replayer:
        made.append(Replayer(plan, progress))
        return made[0]

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = run(factory, args=args if args is not None else [], prog=PROG)
    finally:
        for sig, handler in previous.items():   # run() leaves its own installed
            signal.signal(sig, handler)
    return code, (made[0].stats if made else {})
