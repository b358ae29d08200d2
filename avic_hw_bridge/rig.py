"""An emulated rig in one process: drive emulator + bridge on python-can's `virtual` bus.

For tests and bench/bench_bridge.py (no ROS): `with EmulatedRig("epos4") as rig:` builds the
scenario's emulated arm behind drives of the profile, the bridge side (Hardware, configured),
and a BridgeLoop (more arguments in `loop_kw`) whose joint states are kept in `rig.states`.
`rig.follow(fn)` feeds commands q(t) = fn(t, q0) at the control rate from a thread, as
ik_resolver would.
"""
from __future__ import annotations

import itertools
import os
import threading
import time

import can

from avic_control.scenario import load_scenario
from avic_control.timebase import seconds
from avic_hw_bridge.emulated.profiles import build_emulator
from avic_hw_bridge.hardware import DriveConfig, Hardware

_channels = itertools.count()


class EmulatedRig:
    def __init__(self, profile: str = "epos4", scenario: str = "flat", *, timing: str = "free-run",
                 start: bool = True, loop_kw: dict | None = None, **drive_kw):
        self.scenario = load_scenario(scenario)
        self.channel = f"avic-rig-{os.getpid()}-{next(_channels)}"
        self.cfg = DriveConfig.from_scenario(self.scenario, profile=profile, **drive_kw)
        self.emulator = build_emulator(profile, can.Bus(interface="virtual", channel=self.channel), self.scenario,
                                       scalings=self.cfg.scalings, timing=timing).start()
        self.states: list = []
        self.events: list = []
        self.hw = None
        self.loop = None
        self._follow_stop = threading.Event()
        self._follower = None
        try:
            self.hw = Hardware(self.cfg, can.Bus(interface="virtual", channel=self.channel)).configure()
            self.loop = self.hw.make_loop(timing=timing, on_state=self._on_state, on_event=self._on_event,
                                          **(loop_kw or {}))
            if start:
                self.loop.start()
        except BaseException:
            self.close()
            raise

    def _on_state(self, ns, q, qd, effort) -> None:
        self.states.append((ns, q, qd, effort))

    def _on_event(self, level, message, values) -> None:
        self.events.append((level, message))

    @property
    def bridge(self):
        return self.loop.bridge

    def wait_for(self, predicate, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.002)
        return predicate()

    def wait_state(self, state: str, timeout_s: float = 2.0) -> bool:
        return self.wait_for(lambda: self.bridge.state == state, timeout_s)

    def wait_running(self, timeout_s: float = 2.0) -> bool:
        """RUNNING and a joint state received: the bridge turns RUNNING in a cycle's step, before
        that cycle's feedback reaches on_state, so `states` may still be empty at RUNNING."""
        return self.wait_for(lambda: self.bridge.state == "RUNNING" and bool(self.states), timeout_s)

    def feedback(self):
        return self.hw.bus.feedback(time.monotonic())

    def follow(self, fn) -> None:
        """Send q_cmd = fn(t, q0) (t from the first command, q0 the joint state then) every period;
        after wait_running."""
        q0 = list(self.states[-1][1])
        period = seconds(self.cfg.period_ns)

        def run():
            t0 = time.monotonic()
            k = 0
            while not self._follow_stop.is_set():
                t = k * period
                self.loop.set_command(0, fn(t, q0), None)
                k += 1
                delay = t0 + k * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        self._follow_stop.clear()
        self._follower = threading.Thread(target=run, name="rig-follower", daemon=True)
        self._follower.start()

    def stop_following(self) -> None:
        self._follow_stop.set()
        if self._follower is not None:
            self._follower.join(1.0)
            self._follower = None

    def close(self) -> None:
        self.stop_following()
        if self.loop is not None:
            self.loop.stop()
        if self.hw is not None:
            self.hw.close()
        self.emulator.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
