"""A 1 ms rclpy timer on the steady clock under EventsExecutor, alone: how late are its ticks?

    .venv/bin/python bench/timer_jitter.py [--ticks 3000] [--work-us 0]

plant_sim's free-run mode steps from such a timer (create_timer(control_period_s, tick,
clock=STEADY)). This runs one node with that timer and nothing else, spinning as
avic_ros.runtime.run does (spin_until_future_complete in 0.1 s slices), with
--work-us of busy CPU inside each tick (plant_sim's tick callback is ~0.8 ms in the graph), and
prints the tick intervals (p50, p99, max, share > 1.5 ms) and ticks per wall second. Exits 0.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--work-us", type=float, default=0.0, help="busy CPU per tick")
    args = ap.parse_args()
    from avic_ros.env import ros_environment

    os.environ.update(ros_environment(None))
    import numpy as np
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future

    rclpy.init()
    node = rclpy.create_node("timer_jitter")
    ticks, done = [], Future()
    work_ns = int(args.work_us * 1e3)

    def tick():
        t = time.monotonic_ns()
        ticks.append(t)
        while time.monotonic_ns() - t < work_ns:
            pass
        if len(ticks) >= args.ticks + 100:
            done.set_result(True)

    node.create_timer(0.001, tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
    ex = EventsExecutor()
    ex.add_node(node)
    while not done.done():
        ex.spin_until_future_complete(done, timeout_sec=0.1)
    iv = np.diff(np.array(ticks[100:])) / 1e6
    span = (ticks[-1] - ticks[100]) / 1e9
    print(f"1 ms timer, {args.work_us:g} us work per tick: interval p50 {np.percentile(iv, 50):.3f} p99 "
          f"{np.percentile(iv, 99):.3f} max {iv.max():.2f} ms, {np.mean(iv > 1.5) * 100:.1f} % > 1.5 ms; "
          f"{len(iv) / span:.0f} ticks per s")
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
