"""One hop, measured: ping-pong between two processes (or two nodes of one process) on EventsExecutor.

    .venv/bin/python bench/pingpong.py [--count 2000] [--type JointState|Float64|Clock] [--raw] [--same-process]

The pinger publishes a message on /ping when the previous /pong came back (lockstep, like one
link of the graph) and records the round trip; the ponger answers each /ping with the same
message on /pong from its callback. Round trip / 2 = one hop: publish (Python -> C, CDR, DDS
write), delivery (Fast DDS shared memory, the receive thread, the executor's wake-up), take +
deserialization (C -> Python message) and dispatch of the callback. Prints p50/p99 and the
pinger's CPU per round trip (process and main thread), and exits 0.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _msg(kind: str):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from avic_ros.messages import joint_state

    if kind == "JointState":
        return JointState, joint_state(0, [0.1, 0.2, 0.3], [0.1, 0.2, 0.3], [0.1, 0.2, 0.3])
    if kind == "Float64":
        return Float64, Float64(data=1.0)
    return Clock, Clock()


def ponger_node(args):
    import rclpy

    typ, _ = _msg(args.type)
    node = rclpy.create_node("pong")
    pub = node.create_publisher(typ, "/pong", 10)
    node.create_subscription(typ, "/ping", pub.publish, 10, raw=args.raw)
    return node


def pinger_node(args, done, out):
    import rclpy
    from rclpy.serialization import serialize_message

    typ, proto = _msg(args.type)
    msg = serialize_message(proto) if args.raw else proto
    node = rclpy.create_node("ping")
    pub = node.create_publisher(typ, "/ping", 10)
    st = {"t": 0, "n": -1}

    def on_pong(m):
        now = time.monotonic_ns()
        if st["n"] == 100:
            st["cpu0"], st["thr0"] = time.process_time_ns(), time.thread_time_ns()
        if st["n"] >= 0:
            out.append(now - st["t"])
        st["n"] += 1
        if st["n"] >= args.count + 100:
            node.cpu_per_rt = ((time.process_time_ns() - st["cpu0"]) / args.count / 1e3,
                               (time.thread_time_ns() - st["thr0"]) / args.count / 1e3)
            done.set_result(True)
            return
        st["t"] = time.monotonic_ns()
        pub.publish(msg)

    node.create_subscription(typ, "/pong", on_pong, 10, raw=args.raw)

    def start():
        if st["n"] < 0 and pub.get_subscription_count() >= 1 and node.count_publishers("/pong") >= 1:
            st["n"] = 0
            st["t"] = time.monotonic_ns()
            pub.publish(msg)
    node.create_timer(0.5, start)
    return node


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2000)
    ap.add_argument("--type", default="JointState", choices=("JointState", "Float64", "Clock"))
    ap.add_argument("--raw", action="store_true")
    ap.add_argument("--same-process", action="store_true")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    args = ap.parse_args()
    import os

    from avic_ros.env import ros_environment

    if args.role is None:
        os.environ.update(ros_environment(None))
    import numpy as np
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future

    rclpy.init()
    ex = EventsExecutor()
    if args.role == "pong":
        ex.add_node(ponger_node(args))
        deadline = time.monotonic() + 120
        try:
            while rclpy.ok() and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    done, out = Future(), []
    child = None
    if args.same_process:
        ex.add_node(ponger_node(args))
    else:
        child = subprocess.Popen([sys.executable, __file__, "--role", "pong", "--type", args.type]
                                 + (["--raw"] if args.raw else []))
    pinger = pinger_node(args, done, out)
    ex.add_node(pinger)
    try:
        t_end = time.monotonic() + 60
        while not done.done() and time.monotonic() < t_end:
            ex.spin_until_future_complete(done, timeout_sec=0.1)
    finally:
        if child is not None:
            child.terminate()
            child.wait(timeout=10)
    rt = np.array(out[100:]) / 1e3
    where = "1 process" if args.same_process else "2 processes"
    print(f"pingpong {args.type} {'raw' if args.raw else 'typed'}, {where}: round trip p50 {np.percentile(rt, 50):.1f} "
          f"p99 {np.percentile(rt, 99):.1f} us -> one hop p50 {np.percentile(rt, 50) / 2:.1f} us; pinger CPU per "
          f"round trip {getattr(pinger, 'cpu_per_rt', (np.nan,) * 2)[0]:.1f} us (main thread "
          f"{getattr(pinger, 'cpu_per_rt', (np.nan,) * 2)[1]:.1f})")
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
