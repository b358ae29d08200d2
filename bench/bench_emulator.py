"""The drive emulator's cost per SYNC at 1 kHz free-run, by CAN transport, side by side in one run.

    .venv/bin/python bench/bench_emulator.py [--seconds 5] [--rate 1000] [--repeat 2]
        [--interfaces avic_udp,udp_multicast]

For each interface (alternating, `--repeat` times), a drive_emulator process (3 EPOS4s, no
Net F/T) and a bridge master in this process (hardware.Hardware + BridgeLoop, free-run, no
ROS: the loop answers each joint state with a hold-position command, as ik_resolver would) run
for `--seconds` once the drives are RUNNING. Per cycle of the master:
  emulator CPU   user + system time of the drive_emulator process (/proc/<pid>/stat)
  master CPU     user + system time of this process (its cycle thread and bus reception)
  on_sync        the emulator's work per SYNC, p50 / p99 (its STOPPING line)
  held           plant periods the emulator held for SYNCs that came whole periods late
  late           SYNCs it took a period or more after they came (EmulatedArm.count_late)
  cycles/s       the master's cycle rate (the target is --rate)
avic_udp is avic_hw_bridge.udp_can (compact frames, no own echoes), udp_multicast python-can's.
Prints the table; exit 0 whatever the numbers (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avic_control.scenario import load_scenario, rate_override  # noqa: E402
from avic_hw_bridge.hardware import BusConfig, DriveConfig, Hardware  # noqa: E402
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def _free_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return s.getsockname()[1]


def run(interface: str, seconds: float, rate: float) -> dict:
    port = _free_port()
    emulator = subprocess.Popen(
        [sys.executable, "-m", "avic_hw_bridge.nodes.drive_emulator", "--interface", interface, "--channel",
         DEFAULT_GROUP, "--port", str(port), "--netft-port", "0", "--timing", "free-run", "--rate", f"{rate:g}"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    hw = loop = None
    try:
        if not emulator.stdout.readline().startswith("READY"):
            raise RuntimeError(f"drive_emulator did not start on {interface}")
        scenario = load_scenario("flat", rate_override(rate))
        hw = Hardware(DriveConfig.from_scenario(scenario), BusConfig(interface, DEFAULT_GROUP, 0, port).open())
        hw.configure()
        loop = hw.make_loop(timing="free-run", on_state=lambda ns, q, qd, effort: loop.set_command(ns, q, None))
        loop.start()
        deadline = time.monotonic() + 10
        while loop.bridge.state != "RUNNING" and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        e0, m0, n0, t0 = _cpu_s(emulator.pid), sum(os.times()[:2]), len(loop.stats.cycle), time.monotonic()
        time.sleep(seconds)
        e1, m1, n1, t1 = _cpu_s(emulator.pid), sum(os.times()[:2]), len(loop.stats.cycle), time.monotonic()
        state = loop.bridge.state
    finally:
        if loop is not None:
            loop.stop()
        if hw is not None:
            hw.close()
        emulator.terminate()
        try:
            out = emulator.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:
            emulator.kill()
            out = emulator.communicate()[0]
    cycles = max(n1 - n0, 1)
    work = re.search(r"\((\d+) held for late SYNCs, \d+ SYNCs early, (\d+) SYNCs.*p50 (\d+) us, p99 (\d+) us", out)
    return {"interface": interface, "state": state, "cycles_per_s": cycles / (t1 - t0),
            "emulator_us": (e1 - e0) / cycles * 1e6, "master_us": (m1 - m0) / cycles * 1e6,
            "held": int(work.group(1)) if work else None, "late": int(work.group(2)) if work else None,
            "on_sync_p50_us": int(work.group(3)) if work else None, "on_sync_p99_us": int(work.group(4)) if work else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--interfaces", default="avic_udp,udp_multicast")
    args = p.parse_args(argv)
    interfaces = [i for i in args.interfaces.split(",") if i]
    if args.seconds <= 0 or args.rate <= 0 or args.repeat < 1 or not set(interfaces) <= {"avic_udp", "udp_multicast"}:
        p.error("--seconds and --rate > 0, --repeat >= 1, --interfaces from avic_udp,udp_multicast")
    rows = [run(i, args.seconds, args.rate) for _ in range(args.repeat) for i in interfaces]
    print(f"3 emulated EPOS4s at {args.rate:g} Hz free-run, {args.seconds:g} s a run, master in this process (no ROS)")
    print("  interface      cycles/s | CPU us/cycle: emulator  master | on_sync p50   p99 us | held |  late | end state")
    for r in rows:
        print(f"  {r['interface']:14s} {r['cycles_per_s']:8.0f} | {r['emulator_us']:22.0f} {r['master_us']:7.0f} | "
              f"{r['on_sync_p50_us']:11} {r['on_sync_p99_us']:5} | {r['held']:4} | {r['late']:5} | {r['state']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
