"""Run one avic node with its callbacks and publishes timed (a bench helper, not a node).

    python bench/node_trace.py MODULE [--ros-args ...]      e.g. avic_sim.nodes.plant_sim

Before the node module is imported, rclpy's Node.create_subscription and Node.create_timer are
wrapped so that every callback records (entry, exit) on CLOCK_MONOTONIC (time.monotonic_ns,
one clock for every process of the host) and the thread CPU time it used (time.thread_time_ns:
wall minus CPU = time the thread was preempted or blocked), and Publisher.publish records the
same for each call - the Python -> C conversion, CDR serialization and the DDS write. Each event also keeps
the step stamp of its message (header.stamp / Clock.clock; raw CDR bytes 4..12 for the
recorder's serialized subscriptions; -1 for messages without one), so bench_graph.py can join
the events of one step across processes. The node code is not changed.

Environment:
  AVIC_TRACE_OUT       write the events as JSON there when the node's main() returns
  AVIC_TRACE_CPROFILE  also run main() under cProfile, timed by the thread's CPU clock, and write
                       the 25 top functions (by own time) as text there (the profiler slows
                       the node down a lot: use it for shares, not for latency)

Cost of the instrumentation: two monotonic_ns and two thread_time_ns calls and one list append
per callback and per publish (compare bench_graph.py with --no-trace for its effect).
"""
from __future__ import annotations

import importlib
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rclpy.node  # noqa: E402
import rclpy.publisher  # noqa: E402

from avic_ros.topics import stamp_ns  # noqa: E402

_now = time.monotonic_ns
_cpu = time.thread_time_ns
SUB, TIMER, PUB = 0, 1, 2
EVENTS: list = []          # (kind, index, t_in_ns, t_out_ns, stamp_ns, thread_cpu_ns)
NAMES: dict = {SUB: [], TIMER: [], PUB: {}}
_STAMPED_RAW = {"rosgraph_msgs/msg/Clock", "sensor_msgs/msg/JointState", "geometry_msgs/msg/WrenchStamped",
                "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/Vector3Stamped",
                "diagnostic_msgs/msg/DiagnosticArray"}


def _stamp(msg) -> int:
    header = getattr(msg, "header", None)
    st = header.stamp if header is not None else getattr(msg, "clock", None)
    if st is None:
        return -1
    return st.sec * 1_000_000_000 + st.nanosec


def _type_name(msg_type) -> str:
    mod = msg_type.__module__.split(".")
    return f"{mod[0]}/msg/{msg_type.__name__}"


_orig_sub = rclpy.node.Node.create_subscription
_orig_timer = rclpy.node.Node.create_timer
_orig_publish = rclpy.publisher.Publisher.publish


def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
    index = len(NAMES[SUB])
    NAMES[SUB].append(topic)
    append = EVENTS.append
    if kwargs.get("raw"):
        stamped = _type_name(msg_type) in _STAMPED_RAW

        def timed(data):
            c0, t0 = _cpu(), _now()
            try:
                return callback(data)
            finally:
                append((SUB, index, t0, _now(), stamp_ns(data) if stamped else -1, _cpu() - c0))
    else:
        def timed(msg):
            c0, t0 = _cpu(), _now()
            try:
                return callback(msg)
            finally:
                append((SUB, index, t0, _now(), _stamp(msg), _cpu() - c0))
    return _orig_sub(self, msg_type, topic, timed, qos_profile, **kwargs)


def create_timer(self, timer_period_sec, callback, *args, **kwargs):
    index = len(NAMES[TIMER])
    NAMES[TIMER].append(f"{getattr(callback, '__qualname__', 'timer')}@{timer_period_sec:g}s")
    append = EVENTS.append

    def timed(*a):
        c0, t0 = _cpu(), _now()
        try:
            return callback(*a)
        finally:
            append((TIMER, index, t0, _now(), -1, _cpu() - c0))
    return _orig_timer(self, timer_period_sec, timed, *args, **kwargs)


def publish(self, msg):
    c0, t0 = _cpu(), _now()
    try:
        return _orig_publish(self, msg)
    finally:
        t1, c1 = _now(), _cpu()
        index = self.__dict__.get("_trace_index")
        if index is None:
            index = self._trace_index = NAMES[PUB].setdefault(self.topic_name, len(NAMES[PUB]))
        EVENTS.append((PUB, index, t0, t1, stamp_ns(msg) if isinstance(msg, bytes) else _stamp(msg), c1 - c0))


rclpy.node.Node.create_subscription = create_subscription
rclpy.node.Node.create_timer = create_timer
rclpy.publisher.Publisher.publish = publish


def write(path: str, code) -> None:
    pubs = sorted(NAMES[PUB], key=NAMES[PUB].get)
    Path(path).write_text(json.dumps({"pid": os.getpid(), "exit": code, "subs": NAMES[SUB],
                                      "timers": NAMES[TIMER], "pubs": pubs, "events": EVENTS}))


def main() -> int:
    if len(sys.argv) < 2:
        sys.stderr.write(__doc__)
        return 2
    module = importlib.import_module(sys.argv[1])
    sys.argv = [sys.argv[1].rsplit(".", 1)[-1]] + sys.argv[2:]
    prof_out = os.environ.get("AVIC_TRACE_CPROFILE")
    if prof_out:
        import cProfile
        import io
        import pstats

        prof = cProfile.Profile(time.thread_time)  # CPU time of the thread: preemption does not count
        code = prof.runcall(module.main)
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
        Path(prof_out).write_text(buf.getvalue())
    else:
        code = module.main()
    out = os.environ.get("AVIC_TRACE_OUT")
    if out:
        write(out, code)
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
