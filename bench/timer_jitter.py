"""A 1 ms tick under EventsExecutor, alone: an rclpy timer against a callback paced by the spin
loop (avic_ros.pacer), side by side in one run: how late are the ticks, what does a tick cost?

    .venv/bin/python bench/timer_jitter.py [--ticks 3000] [--work-us 0] [--rounds 2]

One node and nothing else, each arm in turn, `--rounds` times: `timer`, create_timer(0.001,
tick, clock=STEADY) spun as avic_ros.runtime.run spun it before the pacer
(spin_until_future_complete in 0.1 s slices); `paced`, PACER.every(0.001, tick) spun by
rclpy_workarounds.spin_until, as runtime.run spins now (servo_bridge's and plant_sim's
free-run ticks, AvicNode.every). --work-us of busy CPU inside each tick. Prints per arm the
tick intervals (p50, p99, max, share > 1.5 ms), ticks per wall second, the process's CPU per
tick (user + system, every thread: the timer's own thread included) and its voluntary context
switches per tick. Exits 0.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_arm(arm: str, ticks_wanted: int, work_ns: int) -> dict:
    import numpy as np
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future

    from avic_ros.pacer import PACER
    from avic_ros.rclpy_workarounds import spin_until

    node = rclpy.create_node(f"timer_jitter_{arm}")
    ticks, done, marks = [], Future(), {}

    def tick():
        t = time.monotonic_ns()
        ticks.append(t)
        if len(ticks) == 100:
            marks["start"] = resource.getrusage(resource.RUSAGE_SELF)
        while time.monotonic_ns() - t < work_ns:
            pass
        if len(ticks) >= ticks_wanted + 100 and not done.done():
            marks["end"] = resource.getrusage(resource.RUSAGE_SELF)
            done.set_result(True)

    ex = EventsExecutor()
    ex.add_node(node)
    if arm == "timer":
        node.create_timer(0.001, tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        while not done.done():
            ex.spin_until_future_complete(done, timeout_sec=0.1)
    else:
        PACER.every(0.001, tick)
        spin_until(ex, done, lambda: True, 0.1, PACER)
    ex.shutdown()
    node.destroy_node()
    iv = np.diff(np.array(ticks[100:])) / 1e6
    a, b = marks["start"], marks["end"]
    n = len(ticks) - 100
    return {"p50": np.percentile(iv, 50), "p99": np.percentile(iv, 99), "max": iv.max(),
            "over": np.mean(iv > 1.5) * 100, "rate": len(iv) / ((ticks[-1] - ticks[100]) / 1e9),
            "cpu_us": (b.ru_utime - a.ru_utime + b.ru_stime - a.ru_stime) / n * 1e6,
            "switches": (b.ru_nvcsw - a.ru_nvcsw) / n}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--work-us", type=float, default=0.0, help="busy CPU per tick")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    if args.ticks < 10 or args.rounds < 1 or args.work_us < 0:
        ap.error("--ticks >= 10, --rounds >= 1, --work-us >= 0")
    from avic_ros.env import ros_environment

    os.environ.update(ros_environment(None))
    import rclpy

    rclpy.init()
    try:
        rows = [(arm, run_arm(arm, args.ticks, int(args.work_us * 1e3)))
                for _ in range(args.rounds) for arm in ("timer", "paced")]
    finally:
        rclpy.try_shutdown()
    print(f"1 ms tick, {args.work_us:g} us work per tick, {args.ticks} ticks an arm, {args.rounds} rounds")
    for arm, r in rows:
        print(f"  {arm:6s} interval p50 {r['p50']:.3f} p99 {r['p99']:.3f} max {r['max']:.2f} ms, {r['over']:.1f} % > "
              f"1.5 ms; {r['rate']:.0f} ticks per s; CPU {r['cpu_us']:.0f} us a tick, {r['switches']:.1f} "
              "voluntary switches a tick")
    return 0


if __name__ == "__main__":
    sys.exit(main())
