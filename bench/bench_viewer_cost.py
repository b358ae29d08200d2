"""What a best-effort viewer (live_view) costs a composed chain's publishing thread a step: the
DDS copies of the per-step topics at topics.VIEWER_HZ by stamp (intra_process) against every
step, side by side in one run.

    .venv/bin/python bench/bench_viewer_cost.py [--steps 3000] [--repeat 3]

This process holds an IntraProcessBus with a publisher of each per-step topic of the graph
(topics.VIEWER_TOPICS, the messages a 3-joint chain builds); another process subscribes to
each of them as live_view does (raw, best effort, keep last 10). Every 1 ms a step publishes
one message on each topic, stamped 1 ms apart, and flushes the bus's outbox (servo_bridge's
send_deferred); the thread CPU of that (time.thread_time_ns) is the cost. Arms, alternating
`--repeat` times: `viewer rate` (the bus as it is: the viewer gets VIEWER_HZ) and `every step`
(each publisher forced to send every step, as for a reliable subscriber). Also `no viewer`
once, the floor. Prints CPU per step p50 / mean (us) and exits 0 (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SUBSCRIBER = """
import sys, time, rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from avic_ros.messages import message_class
from avic_ros.topics import TOPICS, VIEWER_TOPICS
from avic_sim.nodes.live_view import OBSERVER
rclpy.init()
node = rclpy.create_node("viewer_cost_viewer")
for topic in sorted(VIEWER_TOPICS):
    node.create_subscription(message_class(TOPICS[topic]), topic, lambda data: None, OBSERVER, raw=True)
ex = EventsExecutor()
ex.add_node(node)
deadline = time.monotonic() + 600
try:
    while rclpy.ok() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def step_messages(k: int) -> dict:
    """One step's message of each per-step topic, stamped k ms."""
    from std_msgs.msg import Float64, String

    from avic_ros.messages import joint_state, pose_stamped, vector3_stamped, wrench_stamped

    ns = k * 1_000_000
    q = [0.1, 0.2, 0.3]
    return {"/joint_states": joint_state(ns, q, q, q), "/ft_sensor/raw": wrench_stamped(ns, [1.0] * 6, "ft_sensor"),
            "/wrench": wrench_stamped(ns, [1.0] * 6), "/commanded_pose": pose_stamped(ns, [0.4, 0.1]),
            "/impedance_controller/desired_wrench": wrench_stamped(ns, [1.0] * 6),
            "/impedance_controller/force_error": vector3_stamped(ns, [0.1, 0.2]),
            "/impedance_controller/psi": vector3_stamped(ns, [0.1, 0.2]),
            "/impedance_controller/mode": String(data="contact"), "/joint_command": joint_state(ns, q),
            "/ik_resolver/manipulability": Float64(data=0.01)}


def measure(bus, pubs: dict, first: int, steps: int) -> list[int]:
    """Thread CPU (ns) of each of `steps` steps from step `first` on: publish one message a topic, flush."""
    cpu = []
    for k in range(first, first + steps):
        msgs = step_messages(k)
        c0 = time.thread_time_ns()
        for topic, pub in pubs.items():
            pub.publish(msgs[topic])
        bus.flush()
        cpu.append(time.thread_time_ns() - c0)
        time.sleep(0.001)
    return cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="steps per arm (default 3000)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds of the two arms (default 3)")
    args = ap.parse_args(argv)
    if args.steps < 100 or args.repeat < 1:
        ap.error("--steps must be >= 100, --repeat >= 1")
    from avic_ros.env import ros_environment

    env = ros_environment(None)
    os.environ.update(env)
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from avic_ros.intra_process import LocalPublisher, IntraProcessBus
    from avic_ros.messages import message_class
    from avic_ros.topics import PUBLISH_DEPTH, TOPICS, VIEWER_HZ, VIEWER_TOPICS

    rclpy.init()
    node = rclpy.create_node("viewer_cost_chain")
    bus = IntraProcessBus(SingleThreadedExecutor(), flush_after=None)
    pubs = {topic: bus.publisher(node, node.create_publisher(message_class(TOPICS[topic]), topic, PUBLISH_DEPTH))
            for topic in step_messages(0) if topic in VIEWER_TOPICS}
    k = 0

    def arm(name: str) -> None:
        nonlocal k
        cpu = np.array(measure(bus, pubs, k, args.steps)[100:]) / 1e3
        k += args.steps
        print(f"  {name:12s} CPU a step p50 {np.percentile(cpu, 50):7.1f} us, mean {cpu.mean():7.1f} us", flush=True)

    print(f"{len(pubs)} per-step topics, one message each a step; load average {os.getloadavg()[0]:.1f}")
    arm("no viewer")
    viewer = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], env=env)
    count = LocalPublisher.count
    try:
        deadline = time.monotonic() + 30
        while any(p.dds.get_subscription_count() < 1 for p in pubs.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        for _ in range(args.repeat):
            LocalPublisher.count = count
            for pub in pubs.values():
                pub.remote = -1     # asks the graph again at the next count
            arm(f"{VIEWER_HZ:g} Hz")

            def every_step(pub):
                count(pub)
                pub.every_step = True
            LocalPublisher.count = every_step
            arm("every step")
    finally:
        LocalPublisher.count = count
        viewer.terminate()
        viewer.wait(10)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
