"""What one rclpy publish costs the publishing thread, by where its subscriber is.

    .venv/bin/python bench/pub_cost.py [--count 3000] [--raw]

One process publishes a sensor_msgs/JointState (3 joints, as plant_sim's /joint_states) every
1 ms (sleep between publishes, so each finds the subscriber idle, like a lockstep hop) and
times each publish call: wall (time.monotonic_ns) and thread CPU (time.thread_time_ns).
Cases: no subscriber; one subscriber in the same process (its own EventsExecutor thread);
one subscriber in another process (EventsExecutor, trivial callback). Loopback-only avic DDS
environment. Prints p50/p99 per case and exits 0.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def subscriber(raw: bool) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = rclpy.create_node("pub_cost_sub")
    node.create_subscription(JointState, "/pub_cost_remote", lambda m: None, 10, raw=raw)
    ex = EventsExecutor()
    ex.add_node(node)
    deadline = time.monotonic() + 120
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0


def measure(pub, msg, count: int) -> tuple:
    import numpy as np

    wall, cpu = [], []
    for _ in range(count):
        c0, t0 = time.thread_time_ns(), time.monotonic_ns()
        pub.publish(msg)
        t1, c1 = time.monotonic_ns(), time.thread_time_ns()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
        time.sleep(0.001)
    w, c = np.array(wall[50:]) / 1e3, np.array(cpu[50:]) / 1e3
    return float(np.percentile(w, 50)), float(np.percentile(w, 99)), float(np.percentile(c, 50)), \
        float(np.percentile(c, 99))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=3000)
    ap.add_argument("--raw", action="store_true", help="publish serialized bytes (no Python -> C conversion)")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "sub":
        return subscriber(args.raw)
    from avic_ros.env import ros_environment
    import os

    env = ros_environment(None)
    os.environ.update(env)
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from avic_ros.messages import joint_state

    rclpy.init()
    node = rclpy.create_node("pub_cost_pub")
    pub = node.create_publisher(JointState, "/pub_cost", 10)
    msg = joint_state(0, [0.1, 0.2, 0.3], [0.1, 0.2, 0.3], [0.1, 0.2, 0.3])
    if args.raw:
        msg = serialize_message(msg)
    kind = "raw" if args.raw else "typed"
    print(f"publish of a JointState ({kind}), us: wall p50 / p99, thread CPU p50 / p99")
    res = measure(pub, msg, args.count)
    print(f"  no subscriber          : wall {res[0]:7.1f} / {res[1]:7.1f}   CPU {res[2]:7.1f} / {res[3]:7.1f}")

    local = rclpy.create_node("pub_cost_local")
    local.create_subscription(JointState, "/pub_cost", lambda m: None, 10, raw=args.raw)
    ex = EventsExecutor()
    ex.add_node(local)
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.05) for _ in iter(stop.is_set, True)],
                          daemon=True)
    th.start()
    while pub.get_subscription_count() < 1:
        time.sleep(0.01)
    time.sleep(0.5)
    res = measure(pub, msg, args.count)
    print(f"  subscriber, same proc  : wall {res[0]:7.1f} / {res[1]:7.1f}   CPU {res[2]:7.1f} / {res[3]:7.1f}")
    stop.set()
    th.join()
    ex.remove_node(local)
    local.destroy_node()
    pub = node.create_publisher(JointState, "/pub_cost_remote", 10)

    proc = subprocess.Popen([sys.executable, __file__, "--role", "sub"] + (["--raw"] if args.raw else []), env=env)
    try:
        while pub.get_subscription_count() < 1:
            time.sleep(0.01)
        time.sleep(1.0)
        res = measure(pub, msg, args.count)
        print(f"  subscriber, other proc : wall {res[0]:7.1f} / {res[1]:7.1f}   CPU {res[2]:7.1f} / {res[3]:7.1f}")
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
