"""Bridge timing at 1 kHz on python-can's virtual bus (one process, no ROS), measured.

    .venv/bin/python bench/bench_bridge.py [--profile epos4|myrio] [--seconds 5] [--json]

The emulated drives run in the same process (the virtual bus links buses in one process
only), so their work - canopen decoding and one plant step per SYNC, ~0.3 ms - competes for
the GIL with the bridge and is part of the feedback latency measured here. An upstream
stand-in answers every joint state at once with a command (what ik_resolver does), so:

  cycle          one bridge cycle: supervision, RPDOs + SYNC, wait for the TPDOs, decode
  period         between two cycle starts (target 1 ms)
  sync_feedback  SYNC sent -> the feedback of every drive for it received and decoded
  sync_command   SYNC k sent -> the RPDO carrying the command that answers state k sent
                 (~1 period by design: the answer goes out with the next SYNC)
  bridge_step    Bridge.step alone (pure logic, 3 joints)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avic_hw_bridge.bridge import Bridge, BridgeConfig  # noqa: E402
from avic_hw_bridge.drives.base import DriveFeedback  # noqa: E402
from avic_hw_bridge.rig import EmulatedRig  # noqa: E402
from avic_hw_bridge.units import JointLimits  # noqa: E402


def percentiles(values) -> dict:
    a = np.asarray(values) * 1e3
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4)}


def bench_loop(profile: str, seconds: float) -> dict:
    rig = EmulatedRig(profile, start=False)
    loop = rig.loop
    sync_t = {}
    sends = []
    bus_send = rig.hw.bus.send

    def send(*a, **kw):
        sends.append((time.monotonic(), loop._cmd_stamp))
        bus_send(*a, **kw)

    rig.hw.bus.send = send
    loop.on_clock = lambda ns: sync_t.__setitem__(ns, time.monotonic())

    def answer(ns, q, qd, effort):          # the upstream stand-in: hold where the arm is
        loop.set_command(ns, q, None)

    loop.on_state = answer
    try:
        loop.start()
        if not rig.wait_state("RUNNING", 3.0):
            raise RuntimeError(f"drives not enabled: {rig.bridge.status()}")
        time.sleep(0.2)
        n0 = len(loop.stats.cycle), len(loop.stats.feedback), len(loop.stats.period), len(sends)
        overruns0 = loop.stats.overruns
        time.sleep(seconds)
        loop.stop()
        stats = loop.stats
        latency, seen = [], set()
        for t_send, stamp in sends[n0[3]:]:
            if stamp in sync_t and stamp not in seen:
                seen.add(stamp)
                latency.append(t_send - sync_t[stamp])
        return {"profile": profile, "seconds": seconds, "state": rig.bridge.state,
                "cycle": percentiles(stats.cycle[n0[0]:]), "period": percentiles(stats.period[n0[2]:]),
                "sync_feedback": percentiles(stats.feedback[n0[1]:]), "sync_command": percentiles(latency),
                "overruns": stats.overruns - overruns0,
                "late_feedback": rig.hw.bus.diagnostics()["late_feedback"]}
    finally:
        rig.close()


def bench_step(n: int = 20000) -> dict:
    b = Bridge(BridgeConfig([JointLimits(-2.8, 2.8, 3.0)] * 3, 1_000_000))
    b.start(0.0)
    fb = [DriveFeedback(0.1, 0.0, 0.0, "enabled", True, True)] * 3
    b.step(0.0, fb)
    times = []
    for k in range(n):
        b.set_command([0.1, 0.1, 0.1], None, k * 1e-3)
        t = time.perf_counter()
        b.step(k * 1e-3, fb)
        times.append(time.perf_counter() - t)
    return percentiles(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", choices=("epos4", "myrio", "both"), default="both")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    profiles = ("epos4", "myrio") if args.profile == "both" else (args.profile,)
    result = {"bridge_step": bench_step(), "loops": [bench_loop(pr, args.seconds) for pr in profiles]}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"Bridge.step (3 joints): p50 {result['bridge_step']['p50_ms'] * 1e3:.1f} us, "
          f"p99 {result['bridge_step']['p99_ms'] * 1e3:.1f} us")
    for r in result["loops"]:
        print(f"{r['profile']} on the virtual bus at 1 kHz for {r['seconds']:g} s (state {r['state']}, "
              f"{r['overruns']} overruns, {r['late_feedback']} late feedbacks):")
        for key in ("cycle", "period", "sync_feedback", "sync_command"):
            s = r[key]
            print(f"  {key:14s} p50 {s['p50_ms']:.3f} ms  p99 {s['p99_ms']:.3f} ms  max {s['max_ms']:.3f} ms  (n={s['n']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
