"""The avic <-> myRIO-1900 CAN protocol (docs/myrio_can_protocol.md): codec and master side, the
drive profile `myrio` (a drives.base.DriveBus).

The myRIO runs the joint PID loops; the bridge sends one setpoint frame per joint per cycle
and the myRIO answers each with one feedback frame (and every `telemetry_every` cycles a
telemetry frame with current and voltage). Classic CAN, 11-bit ids, 8 data bytes, little-
endian, every frame protected by a sequence counter and a CRC-8/SAE-J1850 computed over the
CAN id (2 bytes, little-endian) and data bytes 0..6. The doc is the specification; this
module implements it and is what the tests check it against.

Frames (j = joint index 0..N-1, ids relative to `base`, default 0x100):
  setpoint   base + 0x10 + j   bridge -> myRIO
     0 seq u8 | 1 command u8 | 2-4 target position i24 (inc) | 5-6 velocity i16 (16 inc/s) | 7 crc
  feedback   base + 0x30 + j   myRIO -> bridge
     0 seq u8 (echo) | 1 status u8 | 2-4 position i24 (inc) | 5-6 velocity i16 (16 inc/s) | 7 crc
  telemetry  base + 0x50 + j   myRIO -> bridge
     0 seq u8 | 1 fault code u8 | 2-3 current i16 (mA) | 4-5 voltage i16 (mV) | 6 reserved 0 | 7 crc

Every decoder validates the id, the length (8), the CRC and the version nibble, and raises
`FrameError` with a `reason` (`id`, `length`, `crc`, `version`, `stale`); `MyRioBus` counts
rejections by reason, and keeps each joint's since the last setpoints (`unanswered`). A
feedback whose seq is not the seq of the last setpoint is `stale`.
"""
from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass

import can

from avic_control.plant.motor import DcMotor
from avic_control.timebase import seconds
from avic_hw_bridge.drives.base import DriveBus, DriveFeedback, Reception, can_bus_off
from avic_hw_bridge.udp_can import burst
from avic_hw_bridge.units import JointLimits, JointScaling

PROTOCOL_VERSION = 1
DEFAULT_BASE = 0x100
SETPOINT, FEEDBACK, TELEMETRY = 0x10, 0x30, 0x50
MAX_JOINTS = 16
VELOCITY_LSB = 16.0          # inc/s per velocity unit
I24_MIN, I24_MAX = -(1 << 23), (1 << 23) - 1

# command byte (setpoint byte 1): bits 0-3 flags, bits 4-7 protocol version
CMD_ENABLE, CMD_QUICK_STOP, CMD_FAULT_RESET = 0x01, 0x02, 0x04
# status byte (feedback byte 1)
ST_ENABLED, ST_FAULT, ST_QUICK_STOP, ST_FOLLOWING_ERROR, ST_WATCHDOG, ST_SATURATED = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20
# fault codes (telemetry byte 1)
FAULT_CODES = {0: "none", 1: "following error", 2: "setpoint watchdog", 3: "encoder", 4: "overcurrent",
               5: "undervoltage", 6: "external"}


class FrameError(ValueError):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc8(data: bytes, init: int = 0xFF) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check '123456789' = 0x4B)."""
    crc = init
    for b in data:
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def frame_crc(can_id: int, payload7: bytes) -> int:
    return crc8(struct.pack("<H", can_id) + bytes(payload7))


def _i24(value: int) -> bytes:
    if not I24_MIN <= value <= I24_MAX:
        raise ValueError(f"position {value} inc outside the int24 range")
    return (value & 0xFFFFFF).to_bytes(3, "little")


def _from_i24(b: bytes) -> int:
    v = int.from_bytes(b, "little")
    return v - (1 << 24) if v & 0x800000 else v


def _i16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


@dataclass(frozen=True)
class Setpoint:
    joint: int
    seq: int
    command: int          # CMD_* flags
    position: int         # inc
    velocity: int         # units of VELOCITY_LSB inc/s


@dataclass(frozen=True)
class Feedback:
    joint: int
    seq: int
    status: int
    position: int
    velocity: int


@dataclass(frozen=True)
class Telemetry:
    joint: int
    seq: int
    fault_code: int
    current_mA: int
    voltage_mV: int


def _pack(can_id: int, body7: bytes) -> bytes:
    return body7 + bytes([frame_crc(can_id, body7)])


def encode_setpoint(sp: Setpoint, base: int = DEFAULT_BASE) -> tuple[int, bytes]:
    can_id = base + SETPOINT + sp.joint
    body = bytes([sp.seq & 0xFF, (PROTOCOL_VERSION << 4) | (sp.command & 0x0F)]) + _i24(sp.position) + \
        struct.pack("<h", _i16(sp.velocity))
    return can_id, _pack(can_id, body)


def encode_feedback(fb: Feedback, base: int = DEFAULT_BASE) -> tuple[int, bytes]:
    can_id = base + FEEDBACK + fb.joint
    body = bytes([fb.seq & 0xFF, fb.status & 0xFF]) + _i24(fb.position) + struct.pack("<h", _i16(fb.velocity))
    return can_id, _pack(can_id, body)


def encode_telemetry(t: Telemetry, base: int = DEFAULT_BASE) -> tuple[int, bytes]:
    can_id = base + TELEMETRY + t.joint
    body = bytes([t.seq & 0xFF, t.fault_code & 0xFF]) + struct.pack("<hh", _i16(t.current_mA), _i16(t.voltage_mV)) + b"\0"
    return can_id, _pack(can_id, body)


def _check(can_id: int, data: bytes, base: int, kind: int, n_joints: int) -> int:
    joint = can_id - base - kind
    if not 0 <= joint < n_joints:
        raise FrameError("id", f"id 0x{can_id:03X} is not a frame of this kind for {n_joints} joints")
    if len(data) != 8:
        raise FrameError("length", f"id 0x{can_id:03X}: {len(data)} bytes, need 8")
    if frame_crc(can_id, data[:7]) != data[7]:
        raise FrameError("crc", f"id 0x{can_id:03X}: bad CRC")
    return joint


def decode_setpoint(can_id: int, data: bytes, base: int = DEFAULT_BASE, n_joints: int = MAX_JOINTS) -> Setpoint:
    data = bytes(data)
    joint = _check(can_id, data, base, SETPOINT, n_joints)
    if data[1] >> 4 != PROTOCOL_VERSION:
        raise FrameError("version", f"protocol version {data[1] >> 4}, need {PROTOCOL_VERSION}")
    return Setpoint(joint, data[0], data[1] & 0x0F, _from_i24(data[2:5]), struct.unpack_from("<h", data, 5)[0])


def decode_feedback(can_id: int, data: bytes, base: int = DEFAULT_BASE, n_joints: int = MAX_JOINTS) -> Feedback:
    data = bytes(data)
    joint = _check(can_id, data, base, FEEDBACK, n_joints)
    return Feedback(joint, data[0], data[1], _from_i24(data[2:5]), struct.unpack_from("<h", data, 5)[0])


def decode_telemetry(can_id: int, data: bytes, base: int = DEFAULT_BASE, n_joints: int = MAX_JOINTS) -> Telemetry:
    data = bytes(data)
    joint = _check(can_id, data, base, TELEMETRY, n_joints)
    cur, volt = struct.unpack_from("<hh", data, 2)
    return Telemetry(joint, data[0], data[1], cur, volt)


def status_state(status: int) -> str:
    """Bridge drive state of a feedback status byte."""
    if status & ST_FAULT:
        return "fault"
    if status & ST_QUICK_STOP:
        return "quick_stop"
    if status & ST_ENABLED:
        return "enabled"
    return "disabled"


def describe_status(status: int) -> str:
    names = [n for bit, n in ((ST_ENABLED, "enabled"), (ST_FAULT, "fault"), (ST_QUICK_STOP, "quick stop"),
                              (ST_FOLLOWING_ERROR, "following error"), (ST_WATCHDOG, "watchdog"),
                              (ST_SATURATED, "saturated")) if status & bit]
    return f"status 0x{status:02X} ({', '.join(names) or 'disabled'})"


class MyRioBus(DriveBus):
    """Master side on a python-can bus: one setpoint per joint per cycle, feedback checked.

    actions (bridge): run/enable -> ENABLE, quick_stop -> ENABLE | QUICK_STOP, fault_reset ->
    FAULT_RESET (then ENABLE once the fault has cleared), disable -> 0. The feedback stream is
    the heartbeat: a joint is not alive when no valid feedback came for `alive_timeout_s`.
    effort = current x torque_constant x gear ratio x gear efficiency (joint N m).
    """

    profile = "myrio"

    @classmethod
    def open(cls, cfg, can_bus: can.BusABC) -> "MyRioBus":
        """The joints of `cfg` (hardware.DriveConfig) on `can_bus`: ids from myrio_base_id, a joint
        silent for heartbeat_timeout_s is lost."""
        return cls(can_bus, cfg.scalings, cfg.limits, cfg.period_ns, base=cfg.myrio_base_id,
                   alive_timeout_s=cfg.heartbeat_timeout_s, torque_constant_nm_a=cfg.torque_constant_nm_a)

    def __init__(self, bus: can.BusABC, scalings: list[JointScaling], limits: list[JointLimits],
                 period_ns: int, *, base: int = DEFAULT_BASE, alive_timeout_s: float = 0.1,
                 torque_constant_nm_a: float = DcMotor.torque_constant_nm_a):
        self.bus = bus
        self.n = len(scalings)
        if not 1 <= self.n <= MAX_JOINTS or len(limits) != self.n:
            raise ValueError(f"need 1..{MAX_JOINTS} joints with one limit each")
        self.scalings, self.limits = scalings, limits
        self.period_s = seconds(period_ns)
        self.base = base
        self.alive_timeout_s = alive_timeout_s
        self.kt = torque_constant_nm_a
        self.seq = 0
        self.rejected = {"id": 0, "length": 0, "crc": 0, "version": 0, "stale": 0}
        self.error_frames = 0
        self.tx_errors = 0
        self.late_feedback = 0
        self._lock = threading.Lock()
        self._fresh = threading.Event()
        self._fb: list[Feedback | None] = [None] * self.n
        self._rx_seq = [-1] * self.n
        self._rx_t = [None] * self.n
        self._heard = [None] * self.n               # when a valid frame of each joint last came
        self._rejected: list[list[str]] = [[] for _ in range(self.n)]   # since the last setpoints
        self._sent_at = time.monotonic()
        self._effort = [0.0] * self.n
        self._fault_code = [0] * self.n
        self._events: list[str] = []
        self._last_status = [0] * self.n
        self._reset_sent = [False] * self.n
        self.notifier = None
        self._t_configured = time.monotonic()

    def configure(self) -> None:
        self._t_configured = time.monotonic()
        self.reception = Reception(self, self.bus, [self.on_message])
        self.reception.start_thread()

    def on_message(self, msg: can.Message) -> None:
        """Every received frame (public for fuzzing); invalid ones are counted, never raised."""
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if msg.is_remote_frame or msg.is_extended_id:
            return
        cid = msg.arbitration_id
        rel = cid - self.base
        try:
            if FEEDBACK <= rel < FEEDBACK + self.n:
                fb = decode_feedback(cid, msg.data, self.base, self.n)
                self._heard[fb.joint] = time.monotonic()
                with self._lock:
                    if fb.seq != self.seq & 0xFF:
                        raise FrameError("stale", f"joint {fb.joint + 1}: seq {fb.seq}, expected {self.seq & 0xFF}")
                    self._fb[fb.joint] = fb
                    self._rx_seq[fb.joint] = self.seq
                    self._rx_t[fb.joint] = time.monotonic()
                    if fb.status != self._last_status[fb.joint] and fb.status & (ST_FAULT | ST_WATCHDOG | ST_FOLLOWING_ERROR):
                        self._events.append(f"joint {fb.joint + 1}: {describe_status(fb.status)}")
                    self._last_status[fb.joint] = fb.status
                    if all(s == self.seq for s in self._rx_seq):
                        self._fresh.set()
            elif TELEMETRY <= rel < TELEMETRY + self.n:
                t = decode_telemetry(cid, msg.data, self.base, self.n)
                self._heard[t.joint] = time.monotonic()
                sc = self.scalings[t.joint]
                self._effort[t.joint] = t.current_mA * 1e-3 * self.kt * sc.gear_ratio * sc.gear_efficiency * sc.direction
                if t.fault_code != self._fault_code[t.joint]:
                    self._fault_code[t.joint] = t.fault_code
                    if t.fault_code:
                        self._events.append(f"joint {t.joint + 1}: fault code {t.fault_code} "
                                            f"({FAULT_CODES.get(t.fault_code, 'unknown')})")
        except FrameError as exc:
            self.rejected[exc.reason] += 1
            for kind, first in (("feedback", FEEDBACK), ("telemetry", TELEMETRY)):
                if first <= rel < first + self.n:
                    self._rejected[rel - first].append(f"{kind} frame rejected ({exc})")

    def command_byte(self, i: int, action: str) -> int:
        status = self._last_status[i]
        if action in ("run", "enable"):
            return CMD_ENABLE
        if action == "quick_stop":
            return CMD_ENABLE | CMD_QUICK_STOP
        if action == "fault_reset":
            return CMD_FAULT_RESET if status & (ST_FAULT | ST_QUICK_STOP | ST_WATCHDOG) else CMD_ENABLE
        return 0

    def send(self, targets_rad, velocities_rad_s, actions) -> None:
        with self._lock:
            self.seq += 1
            self._fresh.clear()
            seq = self.seq
            self._sent_at = time.monotonic()
            self._rejected = [[] for _ in range(self.n)]
        try:
            with burst(self.bus):    # one datagram on the emulated bus (udp_can)
                for i in range(self.n):
                    sc = self.scalings[i]
                    sp = Setpoint(i, seq & 0xFF, self.command_byte(i, actions[i]), sc.rad_to_inc(targets_rad[i]),
                                  _i16(sc.rad_s_to_inc_s(velocities_rad_s[i]) / VELOCITY_LSB))
                    can_id, data = encode_setpoint(sp, self.base)
                    try:
                        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
                    except can.CanError:
                        self.tx_errors += 1
        except can.CanError:
            self.tx_errors += 1

    def wait_feedback(self, timeout_s: float) -> bool:
        ok = self.reception.wait(self._fresh, timeout_s)
        if not ok:
            self.late_feedback += 1
        return ok

    def feedback(self, now: float) -> list[DriveFeedback]:
        out = []
        with self._lock:
            for i in range(self.n):
                fb, sc, t = self._fb[i], self.scalings[i], self._rx_t[i]
                alive = now - (self._t_configured if t is None else t) <= self.alive_timeout_s
                if fb is None:
                    out.append(DriveFeedback(0.0, 0.0, 0.0, "unknown", False, alive))
                    continue
                out.append(DriveFeedback(sc.inc_to_rad(fb.position), sc.inc_s_to_rad_s(fb.velocity * VELOCITY_LSB),
                                         self._effort[i], status_state(fb.status), self._rx_seq[i] == self.seq, alive,
                                         describe_status(fb.status)))
        return out

    def unanswered(self, i: int) -> str:
        """As DriveBus's: joint i's frames rejected since the last setpoints, else 'silent (...)'
        when no valid frame of it came since, else ''."""
        return self.why_unanswered(self._rejected[i], self._heard[i], self._sent_at, f"joint {i + 1}")

    def pop_events(self) -> list[tuple[str, str]]:
        """Fault flags and fault codes as they appear ('joint 2: status 0x0A (fault, following
        error)'), each an error."""
        with self._lock:
            out, self._events = self._events, []
        return [("error", text) for text in out]

    def bus_off(self) -> bool:
        return can_bus_off(self.bus)

    def diagnostics(self) -> dict:
        return {**{f"rejected_{k}": v for k, v in self.rejected.items()}, "error_frames": self.error_frames,
                "tx_errors": self.tx_errors, "late_feedback": self.late_feedback}

    def close(self) -> None:
        hold = [fb.position for fb in self.feedback(time.monotonic())]
        for action in ("quick_stop", "quick_stop", "disable"):
            self.send(hold, [0.0] * self.n, [action] * self.n)
            time.sleep(self.period_s)
        if self.notifier is not None:
            self.reception.stop_thread()

    def shutdown(self) -> None:
        self.bus.shutdown()
