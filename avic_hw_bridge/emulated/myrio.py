"""The emulated myRIO-1900: the device side of docs/myrio_can_protocol.md on a python-can bus,
moving one emulated.arm.EmulatedArm. The drive profile `myrio` of emulated.profiles; the frame
codec is the master's (drives.myrio), one definition for both sides. Fault injection:
emulated.profiles.
"""
from __future__ import annotations

import threading
import time

import can

from avic_control.plant.motor import DcMotor
from avic_hw_bridge.drives import myrio as mp
from avic_hw_bridge.emulated.arm import EmulatedArm
from avic_hw_bridge.emulated.netft import NetFtServer, inject_ft
from avic_hw_bridge.udp_can import burst
from avic_hw_bridge.units import JointScaling


class MyRioEmulator:
    """The myRIO-1900 side of docs/myrio_can_protocol.md for N joints, moving one EmulatedArm.

    When the setpoints of all joints with one new seq are in, it answers each joint with a
    feedback frame (telemetry every `telemetry_every` steps), then steps the plant to the next
    cycle (emulated.arm). Per joint:
    ENABLE tracks the setpoint (ramp with the velocity feed-forward over the period); QUICK
    STOP or a setpoint gap above `watchdog_s` holds the position (status QUICK_STOP /
    WATCHDOG); a following error above `following_error_rad` faults (FAULT +
    FOLLOWING_ERROR, fault code 1) until FAULT_RESET.
    """

    profile = "myrio"
    FAULTS = {"emcy": ("fault_code",), "heartbeat_loss": (), "bus_error": ("count",), "truncated": ("count",),
              "corrupt": ("count",), "following_error": ("offset_rad",)}
    """The drive faults inject takes and the keys of each (emulated.profiles)."""

    @classmethod
    def build(cls, bus: can.BusABC, arm: EmulatedArm, scalings: list[JointScaling], ft: NetFtServer | None = None,
              *, node_ids=None, watchdog_s: float = 0.05, heartbeat_ms: int = 0) -> "MyRioEmulator":
        """emulated.profiles.build_emulator's entry: the motors' torque constant from the arm's
        scenario. node_ids and heartbeat_ms are the EPOS4's: the myRIO's joints are its frame ids
        (from `base`), its feedback stream its heartbeat."""
        kt = DcMotor.from_config(arm.scenario.robot["motor"]).torque_constant_nm_a
        return cls(bus, arm, scalings, ft, watchdog_s=watchdog_s, torque_constant_nm_a=kt)

    def __init__(self, bus: can.BusABC, arm: EmulatedArm, scalings: list[JointScaling],
                 ft: NetFtServer | None = None, *, base: int = mp.DEFAULT_BASE, watchdog_s: float = 0.05,
                 following_error_rad: float = 0.1, telemetry_every: int = 10, torque_constant_nm_a: float = 0.034):
        self.bus, self.arm, self.scalings, self.ft = bus, arm, scalings, ft
        self.n = arm.n
        self.base = base
        self.watchdog_s = watchdog_s
        self.fe_rad = following_error_rad
        self.telemetry_every = telemetry_every
        self.kt = torque_constant_nm_a
        self.status = [0] * self.n
        self.fault_code = [0] * self.n
        self.setpoints: dict[int, mp.Setpoint] = {}
        self.last_seq = None
        self.last_rx = time.monotonic()
        self.silent = [False] * self.n
        self.truncate = [0] * self.n
        self.corrupt = [0] * self.n
        self.fe_offset = [0.0] * self.n
        self.rejected = {"id": 0, "length": 0, "crc": 0, "version": 0, "stale": 0}
        self.steps = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.notifier = None
        self._supervisor = threading.Thread(target=self._supervise, name="myrio-supervisor", daemon=True)

    def start(self) -> "MyRioEmulator":
        self.notifier = can.Notifier(self.bus, [self.on_message], timeout=0.1)
        self._supervisor.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self.notifier is not None:
            self.notifier.stop()
        if self._supervisor.is_alive():
            self._supervisor.join(1.0)
        self.bus.shutdown()

    def on_message(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        rel = msg.arbitration_id - self.base
        if not mp.SETPOINT <= rel < mp.SETPOINT + self.n:
            return
        try:
            sp = mp.decode_setpoint(msg.arbitration_id, msg.data, self.base, self.n)
        except mp.FrameError as exc:
            self.rejected[exc.reason] += 1
            return
        with self._lock:
            if self.last_seq is not None and sp.seq == self.last_seq:
                self.rejected["stale"] += 1
                return
            self.setpoints[sp.joint] = sp
            if len(self.setpoints) == self.n and len({s.seq for s in self.setpoints.values()}) == 1:
                self._cycle(sp.seq, msg.timestamp)

    def _cycle(self, seq: int, arrived: float) -> None:
        t0 = time.perf_counter()
        now = time.monotonic()
        self.arm.catch_up(arrived)
        if self.last_seq is not None:
            self.steps += 1
            if self.ft is not None:
                self.ft.update(self.arm.raw_wrench)
        watchdog = now - self.last_rx > self.watchdog_s and self.last_seq is not None
        self.last_seq, self.last_rx = seq, now
        targets, enabled = [], []
        for j in range(self.n):
            sp, sc = self.setpoints[j], self.scalings[j]
            st = self.status[j]
            q = float(self.arm.plant.q[j])
            if sp.command & mp.CMD_FAULT_RESET:
                st, self.fault_code[j] = 0, 0
                self.fe_offset[j] = 0.0
            elif st & mp.ST_FAULT:
                pass
            elif (watchdog and st & mp.ST_ENABLED) or st & mp.ST_WATCHDOG:   # the protocol: enabled joints
                st = (st | mp.ST_WATCHDOG | mp.ST_QUICK_STOP) & ~mp.ST_ENABLED
            elif sp.command & mp.CMD_QUICK_STOP:
                st = (st | mp.ST_QUICK_STOP) & ~mp.ST_ENABLED
            elif sp.command & mp.CMD_ENABLE:
                if not st & mp.ST_ENABLED:
                    self.arm.freeze(j)
                st = (st | mp.ST_ENABLED) & ~mp.ST_QUICK_STOP
            else:
                st &= ~(mp.ST_ENABLED | mp.ST_QUICK_STOP)
            if st & mp.ST_ENABLED and abs(self.arm.demand(j) - q + self.fe_offset[j]) > self.fe_rad:
                st = (st | mp.ST_FAULT | mp.ST_FOLLOWING_ERROR) & ~mp.ST_ENABLED
                self.fault_code[j] = 1
            if self.status[j] & mp.ST_ENABLED and not st & mp.ST_ENABLED:
                self.arm.freeze(j)
            self.status[j] = st
            targets.append(sc.inc_to_rad(sp.position))
            enabled.append(bool(st & mp.ST_ENABLED))
        self.arm.latch(targets, enabled)
        self.setpoints.clear()
        try:
            with burst(self.bus):    # one datagram on the emulated bus (udp_can)
                self._reply(seq)
        except can.CanError:
            pass
        self.arm.advance()   # to the next cycle's instant, after the reply (emulated.arm)
        self.arm.work_s.append(time.perf_counter() - t0)

    def _reply(self, seq: int) -> None:
        p = self.arm.plant
        for j in range(self.n):
            if self.silent[j]:
                continue
            sc = self.scalings[j]
            fb = mp.Feedback(j, seq, self.status[j], sc.rad_to_inc(float(p.q[j])),
                             round(sc.rad_s_to_inc_s(float(p.qd[j])) / mp.VELOCITY_LSB))
            can_id, data = mp.encode_feedback(fb, self.base)
            if self.truncate[j] > 0:
                self.truncate[j] -= 1
                data = data[:5]
            elif self.corrupt[j] > 0:
                self.corrupt[j] -= 1
                data = data[:7] + bytes([data[7] ^ 0x5A])
            self._send(can_id, data)
            if self.telemetry_every and self.steps % self.telemetry_every == 0:
                current = float(p.current[j])
                t = mp.Telemetry(j, seq, self.fault_code[j], round(current * 1000),
                                 round(float(self.arm.plant.motor_voltage[j]) * 1000))
                self._send(*mp.encode_telemetry(t, self.base))

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except can.CanError:
            pass

    def _supervise(self) -> None:
        while not self._stop.wait(0.01):
            with self._lock:
                if self.last_seq is not None and time.monotonic() - self.last_rx > self.watchdog_s:
                    for j in range(self.n):
                        if self.status[j] & mp.ST_ENABLED:
                            self.arm.freeze(j)
                            self.status[j] = (self.status[j] | mp.ST_WATCHDOG | mp.ST_QUICK_STOP) & ~mp.ST_ENABLED
                            self.fault_code[j] = 2

    def inject(self, kind: str, joint: int = 0, **kw) -> None:
        with self._lock:
            if kind == "emcy":   # an external fault reported by the myRIO
                self.status[joint] = (self.status[joint] | mp.ST_FAULT) & ~mp.ST_ENABLED
                self.fault_code[joint] = int(kw.get("fault_code", 6))
                self.arm.freeze(joint)
            elif kind == "heartbeat_loss":
                self.silent[joint] = True
            elif kind == "bus_error":
                for _ in range(int(kw.get("count", 10))):
                    self.bus.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))
            elif kind == "truncated":
                self.truncate[joint] = int(kw.get("count", 1))
            elif kind == "corrupt":
                self.corrupt[joint] = int(kw.get("count", 1))
            elif kind == "following_error":
                self.fe_offset[joint] = float(kw.get("offset_rad", 0.5))
            else:
                inject_ft(self.ft, kind, kw)
