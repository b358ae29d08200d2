"""drive_emulator: emulated joint drives on a CAN bus + an emulated ATI Net F/T (a plain process).

    drive_emulator [--scenario flat] [--profile epos4|myrio] [--timing free-run|lockstep] [--interface avic_udp]
                   [--channel ff11:...] [--port 43113] [--node-ids 1,2,3] [--heartbeat-ms 0]
                   [--netft-port 49152] [--inject KIND@SECONDS[:joint=J,key=value,...]]... [--run-duration S]
                   [--fifo-priority N] [--check-inject]

No ROS: it speaks CAN (python-can) and UDP only, like the hardware it replaces. The drives
(avic_hw_bridge.emulated.profiles) move the scenario's simulated robot (emulated.arm); the F/T
sensor (emulated.netft) streams on 127.0.0.1 only. `--inject` schedules a fault (see
avic_hw_bridge.emulated.profiles for the kinds and their keys) SECONDS of wall time after the
first SYNC/setpoint, joint J counted from 1 (default 1). Each is checked before anything starts
(one line, exit 2): a known kind, SECONDS a finite number >= 0 before the end of the run
(--run-duration, 0: the scenario's duration_s; a lockstep run takes longer on the wall clock),
J one of the arm's joints, the kind's own keys with values it takes (profiles.check_fault).
`--check-inject` stops there (exit 0): run_hw.sh checks its --inject so before it starts the graph.
Prints `READY` on stdout when it listens, `INJECTED ...` with the plant step and the wall clock
(s since the epoch) of each fault it injects; stops on SIGINT/SIGTERM (exit 0), printing its
plant steps and its work per SYNC (p50, p99, max).

`--fifo-priority N` runs every thread of the emulator at SCHED_FIFO N where the OS permits it
(set once its plant is built and compiled, before any thread starts: they inherit it), so the
emulated drives answer a SYNC in bounded time, as real drives on their own processors do;
every thread sleeps between frames. run_hw.sh passes 40 in free-run (below servo_bridge's
cycle, 50) and 0 in lockstep; AVIC_EMULATOR_FIFO overrides it. The evidence for 40 in
free-run: bench/RESULTS.md, "Emulated drives at SCHED_FIFO".
"""
from __future__ import annotations

import argparse
import math
import numbers
import signal
import sys
import time

from avic_control import yaml_loader
from avic_control.realtime import intent_line, schedule_fifo
from avic_control.scenario import build_arm, load_scenario, parse_overrides, rate_override
from avic_hw_bridge.emulated.arm import scalings_from_scenario
from avic_hw_bridge.emulated.netft import NetFtServer
from avic_hw_bridge.emulated.profiles import EMULATORS, build_emulator, check_fault
from avic_hw_bridge.ft_sources.netft import DEFAULT_PORT
from avic_hw_bridge.hardware import BusConfig

DEFAULT_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"   # interface-local: never leaves the host
INJECT_LOOK_S = 0.005   # the main thread looks this often while a --inject is still to come (its time's grain)
IDLE_LOOK_S = 0.05      # and this often otherwise, for a stop or --duration: each look wakes a CPU


def parse_inject(text: str, profile: str, joints: int, run_s: float) -> tuple[str, float, int, dict]:
    """'emcy@1.5:joint=2,code=0x2310' -> ('emcy', 1.5, 1, {'code': 8976}) for an emulator of
    `profile` with `joints` drives in a run of run_s seconds; values are read by yaml_loader
    (1e-2 a number). ValueError naming the text and what is wrong (the module's docstring)."""
    where = f"--inject {text!r}"
    head, _, tail = text.partition(":")
    kind, sep, at = head.partition("@")
    if not sep:
        raise ValueError(f"{where}: expected KIND@SECONDS[:joint=J,key=value,...]")
    try:
        t = yaml_loader.load(at, where)
        kw = {}
        for item in tail.split(",") if tail else ():
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or not key:
                raise ValueError(f"{where}: expected key=value after the ':', got {item!r}")
            if key in kw:
                raise ValueError(f"{where}: {key} given twice")
            kw[key] = yaml_loader.load(value, where)
    except yaml_loader.YamlError as exc:
        raise ValueError(f"{where}: {exc.problem}") from None
    if not (isinstance(t, numbers.Real) and not isinstance(t, bool) and math.isfinite(t) and 0 <= t < run_s):
        raise ValueError(f"{where}: SECONDS must be a finite number >= 0 before the end of the run at "
                         f"{run_s:g} s, got {at!r}")
    joint = kw.pop("joint", 1)
    if isinstance(joint, bool) or not isinstance(joint, int) or not 1 <= joint <= joints:
        raise ValueError(f"{where}: joint must be 1..{joints}, one of the {joints} drives, got {joint!r}")
    try:
        check_fault(profile, kind, kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return kind, float(t), joint - 1, kw


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="drive_emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="flat")
    p.add_argument("--rate", type=float, default=0.0, metavar="HZ",
                   help="control rate: the scenario's control_period_s becomes 1/HZ (0: the scenario's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a scenario override")
    p.add_argument("--profile", choices=tuple(EMULATORS), default="epos4")
    p.add_argument("--timing", choices=("free-run", "lockstep"), default="free-run",
                   help="the master's: free-run, the plant follows the wall clock as real drives do; "
                        "lockstep, one control period per SYNC")
    p.add_argument("--interface", default="avic_udp",
                   help="python-can interface: avic_udp (avic_hw_bridge.udp_can) or udp_multicast, ...")
    p.add_argument("--channel", default=DEFAULT_GROUP)
    p.add_argument("--port", type=int, default=43113, help="avic_udp / udp_multicast UDP port")
    p.add_argument("--node-ids", default="", help="epos4 node ids, comma separated (default 1..n)")
    p.add_argument("--heartbeat-ms", type=int, default=0, choices=range(0, 65536), metavar="0..65535",
                   help="epos4: each drive's heartbeat producer time (0x1017) at power-up, as saved in a "
                        "real drive (0: none until the master sets it)")
    p.add_argument("--counts-per-rev", type=int, default=4096)
    p.add_argument("--velocity-unit", choices=("rpm", "inc/s"), default="rpm")
    p.add_argument("--netft-port", type=int, default=DEFAULT_PORT, help="0: no F/T sensor")
    p.add_argument("--counts-per-force", type=float, default=1e6)
    p.add_argument("--counts-per-torque", type=float, default=1e6)
    p.add_argument("--watchdog-s", type=float, default=0.05,
                   help="myrio: setpoint watchdog (wall time); lockstep runs need more")
    p.add_argument("--inject", action="append", default=[], metavar="KIND@T[:k=v,...]",
                   help="a fault T s after the first SYNC (repeatable; the module's docstring)")
    p.add_argument("--run-duration", type=float, default=0.0, metavar="S",
                   help="the run's duration, s, every --inject must come before (0: the scenario's duration_s)")
    p.add_argument("--check-inject", action="store_true",
                   help="check the scenario and every --inject, then exit (0: all good) without starting")
    p.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: never)")
    p.add_argument("--fifo-priority", type=int, default=0, choices=range(0, 100), metavar="0..99",
                   help="SCHED_FIFO priority of every emulator thread where the OS permits it (0: not)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    try:
        overrides = {**parse_overrides(args.set), **(rate_override(args.rate) if args.rate else {})}
        scenario = load_scenario(args.scenario, overrides)
        try:
            run_s = scenario.run_duration(args.run_duration)
        except ValueError as exc:
            raise ValueError(f"--run-duration: {exc}") from None
        injects = [parse_inject(text, args.profile, build_arm(scenario).n, run_s) for text in args.inject]
    except ValueError as exc:
        sys.stderr.write(f"drive_emulator: error: {exc}\n")
        return 2
    if args.check_inject:
        return 0
    # The handler only records the signal, taking no lock: it runs in the main thread between two
    # bytecodes, and an Event.set() there deadlocked on the Condition lock that the main thread's
    # own Event.wait() held at that instant (seen: an emulator that never exited on SIGTERM).
    stopping: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: stopping.append(signum))
    ft = None
    if args.netft_port:
        ft = NetFtServer("127.0.0.1", args.netft_port, counts_per_force=args.counts_per_force,
                         counts_per_torque=args.counts_per_torque, period_ns=scenario.period_ns)
    bus = BusConfig(args.interface, args.channel, 0, args.port).open()
    node_ids = [int(v) for v in args.node_ids.split(",")] if args.node_ids else None
    emulator = build_emulator(args.profile, bus, scenario, node_ids=node_ids, ft=ft,
                              scalings=scalings_from_scenario(scenario, args.counts_per_rev, args.velocity_unit),
                              watchdog_s=args.watchdog_s, timing=args.timing, heartbeat_ms=args.heartbeat_ms)
    intent = intent_line(args.fifo_priority, False, threads="every thread of the emulator",
                         fifo_off="--fifo-priority 0 (run_hw.sh: AVIC_EMULATOR_FIFO=0)")
    if intent:
        print(f"drive_emulator: {intent}", flush=True)
    scheduler = schedule_fifo(args.fifo_priority)   # before the first thread: each inherits it
    if ft is not None:
        ft.start()
    emulator.start()
    print(f"READY drive_emulator {args.profile} x{emulator.arm.n} on {args.interface}:{args.channel}"
          + (f", Net F/T on 127.0.0.1:{ft.port}" if ft else "") + f"; scheduler {scheduler}", flush=True)
    pending = sorted(injects, key=lambda item: item[1])
    t0 = None
    started = time.monotonic()
    try:
        while not stopping:
            time.sleep(INJECT_LOOK_S if pending else IDLE_LOOK_S)
            if t0 is None and emulator.arm.steps > 0:
                t0 = time.monotonic()
            while pending and t0 is not None and time.monotonic() - t0 >= pending[0][1]:
                kind, _, joint, kw = pending.pop(0)
                emulator.inject(kind, joint, **kw)
                print(f"INJECTED {kind} joint {joint + 1} {kw} at step {emulator.arm.steps}, "
                      f"wall clock {time.time():.6f} s", flush=True)
            if args.duration and time.monotonic() - started > args.duration:
                break
    finally:
        arm = emulator.arm
        print(f"STOPPING after {arm.steps} plant steps ({arm.held_periods} held for late SYNCs, "
              f"{arm.early_syncs} SYNCs early, "
              f"{arm.late_syncs} SYNCs taken a period or more late); "
              f"{arm.work_summary()}", flush=True)
        emulator.close()
        if ft is not None:
            ft.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
