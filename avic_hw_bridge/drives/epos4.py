"""Maxon EPOS4 (any CiA 402 drive) in cyclic synchronous position mode, master side (pure, no ROS):
the drive profile `epos4`, a drives.base.DriveBus.

Built on python `canopen`: every drive is a `canopen.BaseNode402`; SDO, PDO mapping, NMT,
SYNC and EMCY are canopen's services, the CiA 402 state decoding and the controlword of each
transition are canopen's `State402` tables. What this module adds is the cyclic use of
them, which canopen's blocking helpers (`BaseNode402.state = ...`, `reset_from_fault`) do
not offer: one controlword per SYNC, chosen from `State402.TRANSITIONTABLE`, so a 1 kHz
loop never blocks for the 0.4-0.8 s those helpers wait.

Per drive (`configure`, in NMT PRE-OPERATIONAL, by SDO):
  0x1000 device type checked (profile 402), 0x6502 checked (CSP supported)
  0x6060 = 8 (CSP), 0x60C2 = (period in ms, -3) interpolation period, 0x1006 = SYNC period (us)
  0x6065 following-error window (inc), 0x6066 its time-out (ms), 0x605A quick-stop option 6
  (ramp, then stay in QUICK STOP ACTIVE, so a reset resumes by transition 16), 0x607D
  software position limits from the joint limits, 0x1017 heartbeat producer time, 0x1016:1
  consumer of the master's heartbeat (the drive faults if the master goes silent)
  RPDO1 (sync, type 1): controlword 0x6040 + target position 0x607A      6 bytes
  TPDO1 (sync, type 1): statusword 0x6041 + position actual 0x6064       6 bytes
  TPDO2 (sync, every `tpdo2_every` SYNCs): velocity actual 0x606C + torque actual 0x6077
then NMT OPERATIONAL.

Bus load (commissioning.budget, worst-case bit stuffing): at 1 Mbit/s a 6-byte frame takes
115 bit times and a SYNC 55, so three drives at 1 kHz with TPDO2 on every SYNC need 1.09 ms
per 1 ms cycle (109 %). TPDO2 therefore goes every 4th SYNC by default (83 %); velocity and
effort are then held up to 3 cycles. `avic hw check` says which rate the bus carries.

Per cycle (`send`): RPDO1 of every drive, then SYNC. The drives latch the targets and sample
the actual values at the SYNC and answer with their TPDOs; `wait_feedback` returns when the
TPDO1 of every drive for this SYNC is in (in free-run reading the bus on the cycle's own
thread: drives.base.Reception). The cyclic PDOs are packed and unpacked with one
struct.Struct each, made from the mapping `_map_pdos` writes (`CyclicPdo`), not through
canopen's PdoMap variables, whose cost per frame, several frames a cycle, counts at 1 kHz
(bench/RESULTS.md, "Per-frame costs of the EPOS4 master and emulator").

Supervision: heartbeat consumer per drive (a drive silent for `heartbeat_timeout_s` is
reported `alive = False`: the bridge then quick-stops the others), EMCY decoded (error code,
error register, text) and logged, TPDOs and EMCYs of the wrong length rejected and counted
(canopen itself would raise inside its receive thread) and kept, with what was wrong, until
the next send (`unanswered`: why a drive's answer is missing), CAN error frames and a bus-off
state counted. The master hears its own frames on buses that echo them (python-can
`udp_multicast`): it unsubscribes its own RPDO ids, or canopen would take the RPDO as
periodic and stop sending the controlword.
"""
from __future__ import annotations

import functools
import logging
import struct
import threading
import time
from dataclasses import dataclass, field

import can
import canopen
from canopen import objectdictionary as odlib
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.profiles.p402 import BaseNode402, OperationMode, State402

from avic_control.timebase import seconds
from avic_hw_bridge.drives.base import DriveBus, DriveFeedback, Reception, can_bus_off
from avic_hw_bridge.udp_can import prepared
from avic_hw_bridge.units import JointLimits, JointScaling

log = logging.getLogger(__name__)

DEVICE_TYPE_402 = 0x00020192       # CiA 402, servo drive (EPOS4 reports 0x00020192)
MAXON_VENDOR_ID = 0x000000FB
CSP = OperationMode.CYCLIC_SYNCHRONOUS_POSITION
QUICK_STOP_OPTION_STAY = 6          # ramp with the quick-stop deceleration, stay in QUICK STOP ACTIVE
CW_FAULT_RESET = 0x0080
HEARTBEAT_OPERATIONAL = b"\x05"     # the master's heartbeat frame: its NMT state, 5 = OPERATIONAL (CiA 301)

# EMCY error codes (CiA 301 / 402 and the EPOS4 firmware manual); the first match wins.
EMCY_CODES = [
    (0x0000, 0xFFFF, "error reset / no error"),
    (0x8611, 0xFFFF, "following error"),
    (0x8130, 0xFFFF, "heartbeat (life guard) error"),
    (0x8110, 0xFFFF, "CAN overrun (objects lost)"),
    (0x8120, 0xFFFF, "CAN in error passive mode"),
    (0x8140, 0xFFFF, "CAN recovered from bus off"),
    (0x81FD, 0xFFFF, "CAN bus off"),
    (0x8210, 0xFFFF, "PDO not processed (length error)"),
    (0x8250, 0xFFFF, "RPDO timeout"),
    (0x2310, 0xFFFF, "overcurrent"),
    (0x3210, 0xFFFF, "overvoltage"),
    (0x3220, 0xFFFF, "undervoltage"),
    (0x4210, 0xFFFF, "excess temperature (device)"),
    (0x7320, 0xFFFF, "position sensor error"),
    (0x8A80, 0xFFFF, "software position limit"),
    (0x1000, 0xFF00, "generic error"),
    (0x2000, 0xF000, "current"),
    (0x3000, 0xF000, "voltage"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xFF00, 0xFF00, "device specific"),
]
ERROR_REGISTER_BITS = ["generic", "current", "voltage", "temperature", "communication",
                       "device profile", "reserved", "manufacturer"]


def emcy_text(code: int) -> str:
    """'0x8611 following error': an EMCY or error-history (0x1003) error code in words (EMCY_CODES)."""
    return f"0x{code:04X} " + next((t for c, m, t in EMCY_CODES if code & m == c), "unknown")


def describe_register(register: int) -> str:
    """'register 0x21: generic, device profile': the error register (0x1001) and its bits."""
    bits = [name for i, name in enumerate(ERROR_REGISTER_BITS) if register >> i & 1]
    return f"register 0x{register:02X}{': ' + ', '.join(bits) if bits else ''}"


def describe_emcy(code: int, register: int) -> str:
    """'0x8611 following error (register 0x21: generic, device profile)'."""
    return f"{emcy_text(code)} ({describe_register(register)})"


PDO_SET = (
    ("RPDO", 1, ((0x6040, 0), (0x607A, 0))),    # controlword, target position; transmission type 1
    ("RPDO", 2, ()),                            # switched off
    ("TPDO", 1, ((0x6041, 0), (0x6064, 0))),    # statusword, position actual; type 1
    ("TPDO", 2, ((0x606C, 0), (0x6077, 0))),    # velocity actual, torque actual; type tpdo2_every
)
"""The PDOs the bridge maps on every drive (Epos4Bus._map_pdos): (kind, number, mapped objects)."""


# --- object dictionary --------------------------------------------------------------------

def _var(name, index, subindex, data_type, access, default):
    v = odlib.ODVariable(name, index, subindex)
    v.data_type, v.access_type, v.default = data_type, access, default
    return v


def build_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The objects the bridge uses, with EPOS4 indices and types; the emulator serves the same.

    Built in code rather than read from maxon's EDS so the emulated and the real drive
    share one definition; every object here exists on an EPOS4 with this index and type.
    """
    U8, U16, U32 = odlib.UNSIGNED8, odlib.UNSIGNED16, odlib.UNSIGNED32
    I8, I16, I32 = odlib.INTEGER8, odlib.INTEGER16, odlib.INTEGER32
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    for name, index, dtype, access, default in [
        ("Device type", 0x1000, U32, "ro", DEVICE_TYPE_402),
        ("Error register", 0x1001, U8, "ro", 0),
        ("COB-ID SYNC", 0x1005, U32, "rw", 0x80),
        ("Communication cycle period", 0x1006, U32, "rw", 0),
        ("COB-ID EMCY", 0x1014, U32, "rw", 0x80 + node_id),
        ("Producer heartbeat time", 0x1017, U16, "rw", 0),
        ("Error code", 0x603F, U16, "ro", 0),
        ("Controlword", 0x6040, U16, "rw", 0),
        ("Statusword", 0x6041, U16, "ro", 0),
        ("Quick stop option code", 0x605A, I16, "rw", 2),
        ("Modes of operation", 0x6060, I8, "rw", 0),
        ("Modes of operation display", 0x6061, I8, "ro", 0),
        ("Position actual value", 0x6064, I32, "ro", 0),
        ("Following error window", 0x6065, U32, "rw", 2000),
        ("Following error time out", 0x6066, U16, "rw", 0),
        ("Velocity actual value", 0x606C, I32, "ro", 0),
        ("Motor rated torque", 0x6076, U32, "rw", 93400),   # EPOS4: uN m
        ("Torque actual value", 0x6077, I16, "ro", 0),
        ("Target position", 0x607A, I32, "rw", 0),
        ("Following error actual value", 0x60F4, I32, "ro", 0),
        ("Supported drive modes", 0x6502, U32, "ro", 0x000003ED),
    ]:
        od.add_object(_var(name, index, 0, dtype, access, default))

    def record(name, index, members):
        rec = odlib.ODRecord(name, index)
        rec.add_member(_var("Highest sub-index supported", index, 0, U8, "ro", len(members)))
        for sub, (mname, dtype, access, default) in enumerate(members, start=1):
            rec.add_member(_var(mname, index, sub, dtype, access, default))
        od.add_object(rec)

    record("Consumer heartbeat time", 0x1016, [("Consumer heartbeat time 1", U32, "rw", 0)])
    record("Identity object", 0x1018, [("Vendor-ID", U32, "ro", MAXON_VENDOR_ID),
                                       ("Product code", U32, "ro", 0x60500000),
                                       ("Revision number", U32, "ro", 0),
                                       ("Serial number", U32, "ro", 0)])
    record("Software position limit", 0x607D, [("Min position limit", I32, "rw", -(1 << 31)),
                                               ("Max position limit", I32, "rw", (1 << 31) - 1)])
    record("Interpolation time period", 0x60C2, [("Interpolation time period value", U8, "rw", 1),
                                                 ("Interpolation time index", I8, "rw", -3)])
    defaults = {  # EPOS4-like factory mapping
        0x1600: [0x60400010, 0x607A0020], 0x1601: [],
        0x1A00: [0x60410010, 0x60640020], 0x1A01: [0x606C0020, 0x60770010],
    }
    for n in range(2):
        for com, mapping, base in ((0x1400, 0x1600, 0x200), (0x1800, 0x1A00, 0x180)):
            members = [("COB-ID", U32, "rw", base + 0x100 * n + node_id), ("Transmission type", U8, "rw", 255)]
            if com == 0x1800:
                members += [("Inhibit time", U16, "rw", 0), ("Reserved", U8, "rw", 0),
                            ("Event timer", U16, "rw", 0)]
            kind = "RPDO" if com == 0x1400 else "TPDO"
            record(f"{kind}{n + 1} communication parameter", com + n, members)
            entries = defaults[mapping + n]
            rec = odlib.ODRecord(f"{kind}{n + 1} mapping parameter", mapping + n)
            rec.add_member(_var("Number of mapped objects", mapping + n, 0, U8, "rw", len(entries)))
            for sub in range(1, 9):
                value = entries[sub - 1] if sub <= len(entries) else 0
                rec.add_member(_var(f"Mapping entry {sub}", mapping + n, sub, U32, "rw", value))
            od.add_object(rec)
    return od


# --- CiA 402 helpers on canopen's tables --------------------------------------------------

@functools.lru_cache(maxsize=1024)
def decode_state(statusword: int) -> str:
    """The CiA 402 state name (State402.SW_MASK), 'UNKNOWN' if none matches (remembered: a drive
    repeats a few statuswords, six decodes a cycle)."""
    for state, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def controlword_towards(state: str, target: str = "OPERATION ENABLED") -> int | None:
    """The controlword of the next transition from `state` towards `target`.

    State402.TRANSITIONTABLE when there is a direct transition, else the next state of
    State402.next_state_indirect (as BaseNode402._next_state does). None from FAULT (that
    needs the fault-reset edge) and from states with no way on.
    """
    if state == target:
        return State402.CW_OPERATION_ENABLED if target == "OPERATION ENABLED" else None
    if (state, target) in State402.TRANSITIONTABLE:
        return State402.TRANSITIONTABLE[(state, target)]
    nxt = State402.next_state_indirect(state)
    if nxt is None or state == "FAULT":
        return None
    return State402.TRANSITIONTABLE.get((state, nxt))


# Bridge drive states (DriveFeedback.state) of each CiA 402 state.
BRIDGE_STATE = {
    "OPERATION ENABLED": "enabled", "QUICK STOP ACTIVE": "quick_stop", "FAULT": "fault",
    "FAULT REACTION ACTIVE": "fault", "SWITCH ON DISABLED": "disabled", "READY TO SWITCH ON": "disabled",
    "SWITCHED ON": "disabled", "NOT READY TO SWITCH ON": "disabled", "UNKNOWN": "unknown",
}


class CyclicPdo:
    """One mapped PDO as a struct.Struct of its objects' types, in mapping order."""

    def __init__(self, pdo):
        self.cob_id = pdo.cob_id
        self.indices = [var.index for var in pdo]
        self.struct = struct.Struct("<" + "".join(odlib.ODVariable.STRUCT_TYPES[var.od.data_type].format.lstrip("<")
                                                  for var in pdo))

    def pack(self, *values) -> bytes:
        return self.struct.pack(*values)

    def unpack_into(self, data: bytes, values: dict) -> None:
        """The objects' values by index into `values` (BaseNode402.tpdo_values)."""
        for index, value in zip(self.indices, self.struct.unpack(data)):
            values[index] = value


@dataclass
class EmcyRecord:
    node_id: int
    code: int
    register: int
    data: bytes
    t: float

    @property
    def text(self) -> str:
        return f"node {self.node_id}: EMCY {describe_emcy(self.code, self.register)}"


@dataclass
class BusCounters:
    rx_invalid: int = 0          # frames of a known id with the wrong length
    error_frames: int = 0
    tx_errors: int = 0
    late_feedback: int = 0
    emcy: int = 0
    extra: dict = field(default_factory=dict)


class _ErrorFrameListener(can.Listener):
    def __init__(self, counters: BusCounters):
        self.counters = counters

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.counters.error_frames += 1


class Epos4Bus(DriveBus):
    """N EPOS4 drives on one canopen Network: configuration, one exchange per SYNC, supervision.

    actions per drive (from the bridge): 'enable', 'run', 'quick_stop', 'fault_reset',
    'disable'. Each becomes one controlword per cycle.
    """

    profile = "epos4"

    @classmethod
    def open(cls, cfg, can_bus: can.BusABC) -> "Epos4Bus":
        """A canopen Network on `can_bus` with the drives of `cfg` (hardware.DriveConfig), connected."""
        network = canopen.Network(can_bus)
        bus = cls(network, cfg.node_ids, cfg.scalings, cfg.limits, cfg.period_ns, master_node_id=cfg.master_node_id,
                  heartbeat_ms=cfg.heartbeat_ms, heartbeat_timeout_s=cfg.heartbeat_timeout_s,
                  following_error_window_rad=cfg.following_error_rad, tpdo2_every=cfg.tpdo2_every)
        network.connect()
        bus.reception = Reception(network, network.bus, network.listeners, on_data=network.notify)
        bus.reception.stop_thread()     # connect's Notifier: a ReceiveThread in its place
        bus.reception.start_thread()
        return bus

    def __init__(self, network: canopen.Network, node_ids, scalings: list[JointScaling],
                 limits: list[JointLimits], period_ns: int, *, master_node_id: int = 0x7F,
                 heartbeat_ms: int = 20, heartbeat_timeout_s: float = 0.1,
                 following_error_window_rad: float = 0.05, following_error_timeout_ms: int = 10,
                 tpdo2_every: int = 4, sdo_timeout_s: float = 0.5):
        if not (len(node_ids) == len(scalings) == len(limits)) or not node_ids:
            raise ValueError("need one scaling and one limit per node id")
        if len(set(node_ids)) != len(node_ids) or not all(1 <= i <= 127 for i in node_ids):
            raise ValueError(f"node ids must be distinct and in 1..127, got {list(node_ids)}")
        if master_node_id in node_ids:
            raise ValueError("master_node_id must differ from the drives' ids")
        if not 1 <= tpdo2_every <= 240:
            raise ValueError("tpdo2_every must be in 1..240")
        self.network = network
        self.ids = list(node_ids)
        self.n = len(self.ids)
        self.scalings = scalings
        self.limits = limits
        self.period_ns = int(period_ns)
        self.period_s = seconds(self.period_ns)
        self.master_node_id = master_node_id
        self.heartbeat_ms = int(heartbeat_ms)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.fe_window_rad = float(following_error_window_rad)
        self.fe_timeout_ms = int(following_error_timeout_ms)
        self.tpdo2_every = int(tpdo2_every)
        self.counters = BusCounters()
        self.emcy_log: list[EmcyRecord] = []
        self._emcy_new: list[EmcyRecord] = []
        self.nodes: list[BaseNode402] = []
        for node_id in self.ids:
            node = BaseNode402(node_id, build_object_dictionary(node_id))
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            self.network.add_node(node)
            self.nodes.append(node)
        self._lock = threading.Lock()
        self._fresh = threading.Event()
        self._cycle = 0
        self._rx_cycle = [-1] * self.n
        self._heard = [None] * self.n            # when a valid frame of each drive last came
        self._rejected = [[] for _ in self.ids]  # each drive's frames rejected since the last send
        self._sent_at = time.monotonic()
        self._heartbeat_t = [None] * self.n
        self._last_cw = [0] * self.n
        self._last_target = [0] * self.n
        self._details = [(None, "")] * self.n   # ((statusword, newest EMCY), feedback's detail) per drive
        self._rpdo1: list[CyclicPdo] = []
        self._hb_task = None            # canopen's periodic heartbeat task; None while on the cycle
        self._hb_due = None             # on the cycle: when _exchange next adds the heartbeat
        self._configured = False
        self.network.listeners.append(_ErrorFrameListener(self.counters))

    # --- configuration ---------------------------------------------------------------
    def configure(self) -> None:
        """SDO configuration and PDO mapping of every drive, then NMT OPERATIONAL."""
        ms, rest = divmod(self.period_ns, 1_000_000)     # 0x60C2: value x 10^-3 s
        if rest or not 1 <= ms <= 255:
            raise ValueError(f"the interpolation period must be a whole number of ms in 1..255, got {self.period_s} s")
        for i, node in enumerate(self.nodes):
            node.nmt.state = "PRE-OPERATIONAL"
            device_type = node.sdo[0x1000].raw
            if device_type & 0xFFFF != 0x0192:
                raise RuntimeError(f"node {node.id}: device type 0x{device_type:08X} is not a CiA 402 drive")
            if not node.is_op_mode_supported("CYCLIC SYNCHRONOUS POSITION"):
                raise RuntimeError(f"node {node.id}: cyclic synchronous position mode not supported")
            sc, lim = self.scalings[i], self.limits[i]
            lo, hi = lim.inc_range(sc)
            writes = [
                (0x6060, None, CSP),
                (0x60C2, 1, ms), (0x60C2, 2, -3),
                (0x1006, None, self.period_ns // 1000),   # the SYNC period, us
                (0x6065, None, max(1, round(abs(self.fe_window_rad * sc.inc_per_rad)))),
                (0x6066, None, self.fe_timeout_ms),
                (0x605A, None, QUICK_STOP_OPTION_STAY),
                (0x607D, 1, lo), (0x607D, 2, hi),
                (0x6076, None, round(sc.rated_torque_mNm * 1000)),
                (0x1016, 1, (self.master_node_id << 16) | round(self.heartbeat_timeout_s * 1000)),
                (0x1017, None, self.heartbeat_ms),
            ]
            for index, sub, value in writes:
                (node.sdo[index] if sub is None else node.sdo[index][sub]).raw = value
            self._map_pdos(node)
            # The mode of operation is set once by SDO above, on purpose not in a PDO: silence
            # canopen's advice to map it.
            logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
            node.setup_402_state_machine(read_pdos=False)
            self._wire(i, node)
        self._start_heartbeat()
        for node in self.nodes:
            node.nmt.state = "OPERATIONAL"
        deadline = time.monotonic() + max(1.0, 5 * self.heartbeat_timeout_s)
        while not all(self._heartbeat_t) and time.monotonic() < deadline:
            time.sleep(0.005)
        silent = [node.id for node, t in zip(self.nodes, self._heartbeat_t) if t is None]
        if silent:
            raise RuntimeError(f"no heartbeat from node(s) {silent} after configuring them")
        self._configured = True

    def _start_heartbeat(self) -> None:
        self._hb_task = self.network.send_periodic(0x700 + self.master_node_id, HEARTBEAT_OPERATIONAL,
                                                   self.heartbeat_ms / 1000.0)

    def receive_on_cycle(self, on: bool) -> None:
        """As DriveBus's; and while on, the master's heartbeat goes out with the cycle's frames
        (`_exchange`), not from canopen's periodic task: that thread would take the interpreter
        lock 50 times a second while the cycle on the other core waits for it (bench/RESULTS.md,
        "Per-frame costs of the EPOS4 master and emulator"). A cycle that stops then silences the
        heartbeat too, as the drives' consumers (0x1016) should see."""
        super().receive_on_cycle(on)
        if on and self._hb_task is not None:
            self._hb_task.stop()
            self._hb_task, self._hb_due = None, 0.0
        elif not on and self._hb_due is not None:
            self._hb_due = None
            if self._configured:
                self._start_heartbeat()

    def _map_pdos(self, node: BaseNode402) -> None:
        node.rpdo.read()
        node.tpdo.read()
        for kind, number, objects in PDO_SET:
            pdo = (node.rpdo if kind == "RPDO" else node.tpdo)[number]
            pdo.clear()
            for index, sub in objects:
                pdo.add_variable(index, sub)
            if objects:
                pdo.trans_type = self.tpdo2_every if (kind, number) == ("TPDO", 2) else 1
            pdo.enabled = bool(objects)
            pdo.save()

    def _wire(self, i: int, node: BaseNode402) -> None:
        net = self.network
        # Own RPDOs: a bus that echoes frames would make canopen take them as periodic.
        for pdo in node.rpdo.values():
            if pdo.enabled and pdo.cob_id in net.subscribers:
                net.unsubscribe(pdo.cob_id, pdo.on_message)
        # TPDOs: length-checked, then unpacked into the node's tpdo_values (as canopen's
        # BaseNode402 would); RPDO1 packed by send()
        self._rpdo1.append(CyclicPdo(node.rpdo[1]))
        for n, pdo in enumerate((node.tpdo[1], node.tpdo[2]), start=1):
            net.unsubscribe(pdo.cob_id, pdo.on_message)
            net.subscribe(pdo.cob_id, self._checked(i, f"TPDO{n}", self._on_tpdo(i, CyclicPdo(pdo), n == 1),
                                                    len(pdo.data)))
        net.unsubscribe(0x80 + node.id, node.emcy.on_emcy)
        net.subscribe(0x80 + node.id, self._checked(i, "EMCY", node.emcy.on_emcy, 8))
        node.emcy.add_callback(lambda e, nid=node.id: self._on_emcy(nid, e))
        net.unsubscribe(0x700 + node.id, node.nmt.on_heartbeat)
        # a heartbeat state canopen does not know would break its NMT logging later
        net.subscribe(0x700 + node.id, self._checked(i, "heartbeat", node.nmt.on_heartbeat, 1,
                                                      lambda d: d[0] & 0x7F in NMT_STATES))
        node.nmt.add_heartbeat_callback(lambda _state, i=i: self._on_heartbeat(i))

    def _checked(self, i: int, what: str, handler, length: int, valid=None):
        """handler for drive i's `what` frames of `length` bytes (and valid(data), if given); any
        other is counted and kept for unanswered()."""
        def on_frame(can_id, data, timestamp):
            if len(data) != length or (valid is not None and not valid(data)):
                self.counters.rx_invalid += 1
                self._rejected[i].append(f"{what} 0x{can_id:03X} of {len(data)} bytes rejected ({length} expected)"
                                         if len(data) != length else
                                         f"{what} 0x{can_id:03X} rejected (data {bytes(data).hex()})")
                return
            self._heard[i] = time.monotonic()
            handler(can_id, data, timestamp)
        return on_frame

    def _on_tpdo(self, i: int, layout: CyclicPdo, first: bool):
        values = self.nodes[i].tpdo_values

        def on_frame(can_id, data, timestamp):
            layout.unpack_into(data, values)
            if first:
                self._on_tpdo1(i)
        return on_frame

    def _on_tpdo1(self, i: int) -> None:
        with self._lock:
            self._rx_cycle[i] = self._cycle
            if all(c == self._cycle for c in self._rx_cycle):
                self._fresh.set()

    def _on_heartbeat(self, i: int) -> None:
        self._heartbeat_t[i] = time.monotonic()

    def _on_emcy(self, node_id: int, e: EmcyError) -> None:
        rec = EmcyRecord(node_id, e.code, e.register, bytes(e.data), time.monotonic())
        self.counters.emcy += 1
        self.emcy_log.append(rec)
        del self.emcy_log[:-100]
        self._emcy_new.append(rec)

    # --- cycle -----------------------------------------------------------------------
    def controlword(self, i: int, action: str) -> int:
        """The controlword for drive i this cycle (fault reset: 0 then the 0x80 edge)."""
        state = decode_state(self.nodes[i].statusword)
        last = self._last_cw[i]
        if action in ("enable", "run"):
            if state in ("FAULT", "FAULT REACTION ACTIVE"):
                return State402.CW_DISABLE_VOLTAGE
            cw = controlword_towards(state)
            return State402.CW_DISABLE_VOLTAGE if cw is None else cw
        if action == "quick_stop":
            return State402.CW_QUICK_STOP if state not in ("FAULT", "FAULT REACTION ACTIVE") else State402.CW_DISABLE_VOLTAGE
        if action == "fault_reset":
            if state == "FAULT":
                return CW_FAULT_RESET if not last & CW_FAULT_RESET else State402.CW_DISABLE_VOLTAGE
            cw = controlword_towards(state)
            return State402.CW_DISABLE_VOLTAGE if cw is None else cw
        return State402.CW_DISABLE_VOLTAGE   # disable

    def send(self, targets_rad, velocities_rad_s, actions) -> None:
        """RPDO1 (controlword + target) of every drive, then SYNC. velocities: unused (CSP)."""
        with self._lock:
            self._cycle += 1
            self._fresh.clear()
            self._sent_at = time.monotonic()
            self._rejected = [[] for _ in self.ids]
        for i in range(self.n):
            self._last_cw[i] = self.controlword(i, actions[i])
            self._last_target[i] = self.scalings[i].rad_to_inc(targets_rad[i])
        self._exchange(self._last_cw)

    def _exchange(self, controlwords) -> None:
        """RPDO1 of every drive (its controlword, its last target), then SYNC, as one burst
        encoded here (udp_can.prepared: canopen's send_message builds a can.Message and takes a
        lock for each frame; bench/RESULTS.md, "Per-frame costs of the EPOS4 master and
        emulator")."""
        frames = [(pdo.cob_id, pdo.pack(cw, target))
                  for pdo, cw, target in zip(self._rpdo1, controlwords, self._last_target)]
        frames.append((self.network.sync.cob_id, b""))
        now = time.monotonic()
        if self._hb_due is not None and now >= self._hb_due:
            frames.append((0x700 + self.master_node_id, HEARTBEAT_OPERATIONAL))
            self._hb_due = now + self.heartbeat_ms / 1000.0
        try:
            prepared(self.network.bus, frames)()
        except can.CanError:
            self.counters.tx_errors += 1

    def wait_feedback(self, timeout_s: float) -> bool:
        ok = self.reception.wait(self._fresh, timeout_s)
        if not ok:
            self.counters.late_feedback += 1
        return ok

    def feedback(self, now: float) -> list[DriveFeedback]:
        out = []
        for i, node in enumerate(self.nodes):
            values, sc = node.tpdo_values, self.scalings[i]
            sw = values.get(0x6041, 0)
            state = decode_state(sw)
            hb = self._heartbeat_t[i]
            alive = hb is not None and now - hb <= self.heartbeat_timeout_s
            out.append(DriveFeedback(
                position=sc.inc_to_rad(values.get(0x6064, 0)), velocity=sc.raw_to_velocity(values.get(0x606C, 0)),
                effort=sc.permille_to_nm(values.get(0x6077, 0)), state=BRIDGE_STATE[state],
                fresh=self._rx_cycle[i] == self._cycle, alive=alive, detail=self._detail(i, sw)))
        return out

    def _detail(self, i: int, sw: int) -> str:
        """Drive i's DriveFeedback.detail: its state, statusword and last EMCY, made again only
        when the statusword or the newest EMCY (the log only grows at its end) changed."""
        key = (sw, self.emcy_log[-1] if self.emcy_log else None)
        cached = self._details[i]
        if cached[0] != key:
            node_id = self.ids[i]
            last = next((e for e in reversed(self.emcy_log) if e.node_id == node_id), None)
            cached = self._details[i] = (key, f"{decode_state(sw)} sw=0x{sw:04X}" + (f", last {last.text}" if last else ""))
        return cached[1]

    def unanswered(self, i: int) -> str:
        """As DriveBus's: drive i's frames rejected since the last send, else 'silent (...)' when
        no valid frame of it (TPDO, EMCY, heartbeat) came since, else ''."""
        return self.why_unanswered(self._rejected[i], self._heard[i], self._sent_at, f"node {self.ids[i]}")

    def pop_events(self) -> list[tuple[str, str]]:
        """EMCYs since the last call, decoded ('node 2: EMCY 0x8611 following error ...'): level
        'ok' for the CiA 301 class 0x00xx (error reset / no error), else 'error'."""
        new, self._emcy_new = self._emcy_new, []
        return [("ok" if e.code & 0xFF00 == 0 else "error", e.text) for e in new]

    def bus_off(self) -> bool:
        return can_bus_off(self.network.bus)

    def diagnostics(self) -> dict:
        c = self.counters
        return {"rx_invalid": c.rx_invalid, "error_frames": c.error_frames, "tx_errors": c.tx_errors,
                "late_feedback": c.late_feedback, "emcy": c.emcy,
                "last_emcy": self.emcy_log[-1].text if self.emcy_log else ""}

    def close(self) -> None:
        """Quick stop, then power off (shutdown) and back to PRE-OPERATIONAL; master heartbeat off."""
        if self._configured:
            for state_cw in (State402.CW_QUICK_STOP, State402.CW_SHUTDOWN):
                self._exchange([state_cw] * self.n)
                time.sleep(2 * self.period_s)
            for node in self.nodes:
                try:
                    node.nmt.state = "PRE-OPERATIONAL"
                except can.CanError:
                    pass
        if self._hb_task is not None:
            self._hb_task.stop()
        self._hb_task, self._hb_due = None, None
        self._configured = False

    def shutdown(self) -> None:
        """Disconnect the canopen Network, which shuts its python-can bus down."""
        self.network.disconnect()


def unpack_emcy(data: bytes) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer bytes) of an 8-byte EMCY; ValueError otherwise."""
    if len(data) != 8:
        raise ValueError(f"an EMCY has 8 bytes, got {len(data)}")
    code, register, extra = struct.unpack("<HB5s", bytes(data))
    return code, register, extra
