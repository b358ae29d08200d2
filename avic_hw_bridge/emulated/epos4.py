"""Emulated EPOS4 drives: N CiA 402 drives (EPOS4 object dictionary) on a python-can bus, moving
one emulated.arm.EmulatedArm. The drive profile `epos4` of emulated.profiles.

Drive semantics (EPOS4 in CSP): at SYNC k the actual values are sampled and the TPDOs sent
(all drives' frames lowest COB-ID first, as CAN arbitration orders them: every TPDO1 before any
TPDO2); the RPDOs received before SYNC k then take effect (a controlword's transition shows in
the next SYNC's statusword), the target is latched and the reference ramps linearly from the
previous target to it over [t_k, t_k+1) (the drive's interpolation over 0x60C2), which the
plant integrates at once, ready for SYNC k+1 (emulated.arm). So a command reaches the arm
one period later than in plant_sim (which holds q_cmd(t_k) from t_k on): the real drive's delay.
Outside OPERATION ENABLED the joint is held where it was when it left that state (the
holding brake of a real axis, emulated by the servo holding that position).

CiA 402 device state machine: `DEVICE_TRANSITIONS` (state, command) -> state, commands
decoded from the controlword by `DEVICE_COMMANDS` (CiA 402 table 'device control commands').
canopen LocalNode glue: the object store holds what the master writes by SDO; the PDOs follow
CiA 301 (emulated.pdo: transmission types, inhibit time, event timer, the configuration read
when NMT goes OPERATIONAL and writable only before); RPDO data are written into the store when
they take effect; TPDO data are read from the drive (the mapped objects, in order), whose actual
values are those sampled at the last SYNC; the master's heartbeat is consumed per 0x1016.

The object dictionary is the master's (drives.epos4.build_object_dictionary): one definition
for both sides. Fault injection: emulated.profiles.
"""
from __future__ import annotations

import dataclasses
import functools
import random
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
from canopen import objectdictionary as odlib
from canopen.sdo import SdoAbortedError

from avic_hw_bridge.drives.base import Reception
from avic_hw_bridge.drives.epos4 import CW_FAULT_RESET, build_object_dictionary
from avic_hw_bridge.emulated.arm import EmulatedArm
from avic_hw_bridge.emulated.netft import NetFtServer, inject_ft
from avic_hw_bridge.emulated.pdo import EMCY_PDO_LENGTH, TPDO_COMM, PdoSet
from avic_hw_bridge.udp_can import burst, prepared
from avic_hw_bridge.units import JointScaling

# --- CiA 402 device side ------------------------------------------------------------------
DEVICE_COMMANDS = [  # (mask, value, command), first match; fault reset is the 0->1 edge of bit 7
    (0x0082, 0x0000, "disable_voltage"),
    (0x0086, 0x0002, "quick_stop"),
    (0x0087, 0x0006, "shutdown"),
    (0x008F, 0x0007, "switch_on"),
    (0x008F, 0x000F, "enable_operation"),
]
DEVICE_TRANSITIONS = {
    ("SWITCH ON DISABLED", "shutdown"): "READY TO SWITCH ON",             # 2
    ("READY TO SWITCH ON", "switch_on"): "SWITCHED ON",                   # 3
    ("READY TO SWITCH ON", "enable_operation"): "OPERATION ENABLED",      # 3 + 4
    ("SWITCHED ON", "enable_operation"): "OPERATION ENABLED",             # 4
    ("OPERATION ENABLED", "switch_on"): "SWITCHED ON",                    # 5
    ("SWITCHED ON", "shutdown"): "READY TO SWITCH ON",                    # 6
    ("READY TO SWITCH ON", "disable_voltage"): "SWITCH ON DISABLED",      # 7
    ("READY TO SWITCH ON", "quick_stop"): "SWITCH ON DISABLED",           # 7
    ("OPERATION ENABLED", "shutdown"): "READY TO SWITCH ON",              # 8
    ("OPERATION ENABLED", "disable_voltage"): "SWITCH ON DISABLED",       # 9
    ("SWITCHED ON", "disable_voltage"): "SWITCH ON DISABLED",             # 10
    ("SWITCHED ON", "quick_stop"): "SWITCH ON DISABLED",                  # 10
    ("OPERATION ENABLED", "quick_stop"): "QUICK STOP ACTIVE",             # 11
    ("QUICK STOP ACTIVE", "disable_voltage"): "SWITCH ON DISABLED",       # 12
    ("QUICK STOP ACTIVE", "enable_operation"): "OPERATION ENABLED",       # 16 (quick-stop option 5..8)
    ("FAULT", "fault_reset"): "SWITCH ON DISABLED",                       # 15
}
STATUSWORD = {  # bit 4 voltage enabled, bit 5 quick stop (1 = not active), bit 9 remote
    "NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0240, "READY TO SWITCH ON": 0x0231,
    "SWITCHED ON": 0x0233, "OPERATION ENABLED": 0x0237, "QUICK STOP ACTIVE": 0x0217,
    "FAULT REACTION ACTIVE": 0x021F, "FAULT": 0x0208,
}
LIVE_OBJECTS = (0x6041, 0x6064, 0x606C, 0x6077, 0x6061, 0x603F, 0x1001, 0x60F4)   # _EmulatedEpos4.on_read's
PACKED_OBJECTS = (0x6041, 0x6064, 0x606C, 0x6077)   # a TPDO of these alone is encoded by one struct (_packer)
ERROR_HISTORY = 0x1003        # CiA 301 pre-defined error field: sub 0 the number of entries, sub 1 the newest
ERROR_HISTORY_LENGTH = 8
VERSIONS = {0x1008: "EPOS4 (avic emulated)", 0x100A: "avic drive emulator"}   # CiA 301 device name, software version
ABORT_NOT_IN_OD = 0x06020000  # CiA 301 SDO abort: object does not exist
MISSING_PDO = (0x1801, 0x1A01)   # fault `pdo_mapping`: the drive has no TPDO2
LOOK_S = 0.005               # the supervisor's look while an event-driven TPDO may fall due on a change
WATCH_S = 0.05               # its longest wait otherwise
HEARTBEAT_CONFIRM_S = 0.01   # the master's heartbeat overdue twice this far apart: the drive faults
SW_FOLLOWS_COMMAND = 0x1000   # CSP: drive follows the command value
SW_FOLLOWING_ERROR = 0x2000


def _controlword_last(write) -> bool:
    return write[0] == 0x6040


def device_command(controlword: int) -> str | None:
    for mask, value, command in DEVICE_COMMANDS:
        if controlword & mask == value:
            return command
    return None


class Cia402Device:
    """The CiA 402 state machine of one emulated drive (no I/O)."""

    def __init__(self):
        self.state = "SWITCH ON DISABLED"   # transitions 0 and 1 happen at power-up
        self.controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.following_error = False

    def on_controlword(self, cw: int) -> str | None:
        """Apply a controlword; returns 'fault_reset' when a reset happened."""
        edge = cw & CW_FAULT_RESET and not self.controlword & CW_FAULT_RESET
        self.controlword = cw
        command = "fault_reset" if edge else device_command(cw)
        nxt = DEVICE_TRANSITIONS.get((self.state, command))
        if nxt is None:
            return None
        self.state = nxt
        if command == "fault_reset":
            self.error_code = self.error_register = 0
            self.following_error = False
            return "fault_reset"
        return None

    def fault(self, code: int, register: int) -> bool:
        """Enter FAULT (fault reaction is immediate here); False if already faulted."""
        if self.state == "FAULT":
            return False
        self.state = "FAULT"
        self.error_code, self.error_register = code, register | 0x01
        return True

    @property
    def statusword(self) -> int:
        sw = STATUSWORD[self.state]
        if self.state == "OPERATION ENABLED":
            sw |= SW_FOLLOWS_COMMAND
        if self.following_error:
            sw |= SW_FOLLOWING_ERROR
        return sw

    @property
    def powered(self) -> bool:
        return self.state == "OPERATION ENABLED"


# --- the drives on the bus ---------------------------------------------------------------
def _emulator_objects(od: canopen.ObjectDictionary, heartbeat_ms: int) -> canopen.ObjectDictionary:
    """The bridge's object dictionary plus what a drive holds beside it and the bridge does not use:
    the error history (0x1003) and version strings (VERSIONS); 0x1017 as saved in the drive
    (`heartbeat_ms`, sent from power-up on)."""
    history = odlib.ODArray("Pre-defined error field", ERROR_HISTORY)
    for sub in range(ERROR_HISTORY_LENGTH + 1):
        v = odlib.ODVariable("Number of errors" if sub == 0 else f"Standard error field {sub}", ERROR_HISTORY, sub)
        v.data_type, v.access_type, v.default = (odlib.UNSIGNED8 if sub == 0 else odlib.UNSIGNED32), "ro", 0
        history.add_member(v)
    od.add_object(history)
    for index, text in VERSIONS.items():
        v = odlib.ODVariable("Manufacturer device name" if index == 0x1008 else "Manufacturer software version", index)
        v.data_type, v.access_type, v.default = odlib.VISIBLE_STRING, "const", text
        od.add_object(v)
    od[0x1017].default = int(heartbeat_ms)
    return od


class _EmulatedEpos4:
    def __init__(self, emulator: "Epos4Emulator", joint: int, node_id: int, heartbeat_ms: int = 0):
        self.em = emulator
        self.joint = joint
        self.node = canopen.LocalNode(node_id, _emulator_objects(build_object_dictionary(node_id), heartbeat_ms))
        self.dev = Cia402Device()
        self.history: list[int] = []   # 0x1003, newest first
        self.reads: dict = {}           # (index, subindex or None: all) -> the value an SDO read gives, or an abort code
        self.silent = False
        self.truncate = 0
        self.corrupt = 0
        self.fe_offset_inc = 0
        self.fe_since = None
        self.master_hb = None          # (master id, timeout s)
        self.master_hb_t = None
        self.hb_suspect = None
        od = self.node.object_dictionary
        self.pdos = PdoSet(sum(1 for index in od if TPDO_COMM <= index < TPDO_COMM + 0x200))
        self.operational = False
        self.target = 0
        self.node.add_read_callback(self.on_sdo_read)
        self.node.add_read_callback(self.on_read)
        self.node.add_write_callback(self.on_write)
        self.fe_limits = self._fe_limits()    # 0x6065 window (inc), 0x6066 time-out (s): kept by apply
        self._live = {i: od[i].encode_raw for i in LIVE_OBJECTS}     # read(): the objects on_read answers
        self._formats = {i: od[i].STRUCT_TYPES[od[i].data_type].format.lstrip("<") for i in PACKED_OBJECTS}

    def _fe_limits(self, written: dict | None = None) -> tuple[int, float]:
        value = {i: (written or {}).get(i) or self.node.get_data(i, 0) for i in (0x6065, 0x6066)}
        return int.from_bytes(value[0x6065], "little"), int.from_bytes(value[0x6066], "little") / 1000.0

    @property
    def scaling(self) -> JointScaling:
        return self.em.scalings[self.joint]

    def actual_inc(self) -> int:
        return self.scaling.rad_to_inc(float(self.em.arm.plant.q[self.joint]))

    def on_sdo_read(self, index, subindex, od):
        """What an SDO read sees beside on_read: the error history, and the values faults put in
        `reads` (an int abort code for (index, None): the object does not answer)."""
        if (index, None) in self.reads:
            raise SdoAbortedError(self.reads[index, None])
        if (index, subindex) in self.reads:
            return self.reads[index, subindex]
        if index == ERROR_HISTORY:
            return len(self.history) if subindex == 0 else (self.history[subindex - 1] if subindex <= len(self.history) else 0)
        return None

    def on_read(self, index, subindex, od, sampled=None):
        """The drive's live objects (LIVE_OBJECTS); the actual values as sampled at the last SYNC
        (or in `sampled`, (q, qd, effort))."""
        sc = self.scaling
        q, qd, effort = self.em.sampled if sampled is None else sampled
        if index == 0x6041:
            return self.dev.statusword
        if index == 0x6064:
            return sc.rad_to_inc(float(q[self.joint]))
        if index == 0x606C:
            return sc.velocity_to_raw(float(qd[self.joint]))
        if index == 0x6077:
            effort = float(effort[self.joint])
            return max(-32768, min(32767, sc.nm_to_permille(effort) if abs(effort) < 1e4 else 0))
        if index == 0x6061:
            return self.node.data_store.get(0x6060, {}).get(0, b"\0")[0] if 0x6060 in self.node.data_store else 0
        if index == 0x603F:
            return self.dev.error_code
        if index == 0x1001:
            return self.dev.error_register
        if index == 0x60F4:
            return self.scaling.rad_to_inc(self.em.arm.demand(self.joint)) - self.actual_inc()
        return None

    def on_write(self, index, subindex, od, data):
        """An SDO write (canopen LocalNode's write callback): refused as CiA 301 says, else applied."""
        if (index, None) in self.reads:
            raise SdoAbortedError(self.reads[index, None])
        self.pdos.check_write(self.node, index, subindex, data, self.node.nmt.state == "OPERATIONAL")
        self.apply(index, subindex, data)

    def apply(self, index, subindex, data) -> None:
        """A written value taking effect (SDO or RPDO)."""
        self.em.revision += 1
        if index == 0x6040:
            self.controlword(struct.unpack("<H", bytes(data))[0])
        elif index == 0x607A:
            self.target = struct.unpack("<i", bytes(data))[0]
        elif index in (0x6065, 0x6066):
            self.fe_limits = self._fe_limits({index: bytes(data)})
        elif index == ERROR_HISTORY and subindex == 0:
            self.history.clear()        # CiA 301: writing 0 to sub 0 clears the history
        elif index == 0x1016 and subindex == 1:
            value = struct.unpack("<I", bytes(data))[0]
            master, ms = value >> 16 & 0x7F, value & 0xFFFF
            self.master_hb = (master, ms / 1000.0) if master and ms else None
            if self.master_hb:
                self.em.network.subscribe(0x700 + master, self.em.on_master_heartbeat)

    def mode(self) -> int:
        raw = self.node.data_store.get(0x6060, {}).get(0)
        return struct.unpack("<b", raw)[0] if raw else 0

    def controlword(self, cw: int) -> None:
        before = self.dev.state
        if self.dev.on_controlword(cw) == "fault_reset":
            self.send_emcy(0, 0)
        if before == "OPERATION ENABLED" and self.dev.state != "OPERATION ENABLED":
            self.em.arm.freeze(self.joint)
        if before != "OPERATION ENABLED" and self.dev.state == "OPERATION ENABLED":
            self.em.arm.freeze(self.joint)       # start the ramp from where the joint is
            self.target = self.actual_inc()

    def fault(self, code: int, register: int) -> None:
        was_powered = self.dev.powered
        if self.dev.fault(code, register):
            self.record_error(code)
            self.em.revision += 1
            if was_powered:
                self.em.arm.freeze(self.joint)
            self.send_emcy(code, register | 0x01)

    def record_error(self, code: int) -> None:
        """An error code into the error history (0x1003), newest first."""
        self.history.insert(0, code)
        del self.history[ERROR_HISTORY_LENGTH:]

    def send_emcy(self, code: int, register: int) -> None:
        if not self.silent:
            try:
                self.node.emcy.send(code, register)
            except can.CanError:
                pass

    def on_sdo_request(self, can_id, data, timestamp) -> None:
        """An SDO request, served except in NMT STOPPED (CiA 301: SDO is off there)."""
        if self.node.nmt.state != "STOPPED":
            self.node.sdo.on_request(can_id, data, timestamp)

    def on_nmt(self, can_id, data, timestamp) -> None:
        with self.em._lock:
            self._follow_nmt()

    def _follow_nmt(self) -> None:
        self.em.revision += 1
        net = self.em.network
        if self.node.nmt.state == "OPERATIONAL" and not self.operational:
            for cob_id in self.pdos.start(self.node.get_data):
                net.subscribe(cob_id, self.on_rpdo)
            for pdo in self.pdos.tpdos:
                pdo.pack = self._packer(pdo)
            self.operational = True
            self.events(time.monotonic())
        elif self.node.nmt.state != "OPERATIONAL" and self.operational:
            for cob_id in self.pdos.rpdos:
                net.unsubscribe(cob_id, self.on_rpdo)
            self.pdos.stop()
            self.operational = False

    def _packer(self, pdo):
        """A TPDO mapping only PACKED_OBJECTS: its data from a sample (q, qd, effort) in one
        struct.pack of on_read's values, the bytes `read` gives object by object (None for any
        other TPDO)."""
        if not all(index in PACKED_OBJECTS and subindex == 0 for index, subindex, _ in pdo.mapped):
            return None
        layout = struct.Struct("<" + "".join(self._formats[index] for index, _, _ in pdo.mapped))
        indices = [index for index, _, _ in pdo.mapped]
        on_read = self.on_read
        return lambda sampled: layout.pack(*[on_read(index, 0, None, sampled) for index in indices])

    def on_rpdo(self, can_id, data, timestamp) -> None:
        with self.em._lock:
            if self.silent or not self.operational:
                return
            writes = self.pdos.receive(can_id, data)
            if writes is None:
                self.send_emcy(EMCY_PDO_LENGTH, 0x10)
                return
            self.write(writes)
            self.events(time.monotonic())

    def write(self, writes) -> None:
        """RPDO data taking effect: into the object store, the controlword last (its transition
        then sees the new target). Straight into LocalNode's store, not through its set_data:
        a mapped object is writable and no PDO parameter (emulated.pdo checked the mapping),
        so the SDO checks have nothing to refuse, and their lookup would cost a SYNC its time
        (bench/RESULTS.md, "Per-frame costs of the EPOS4 master and emulator")."""
        if not writes:
            return
        store = self.node.data_store
        for index, subindex, data in sorted(writes, key=_controlword_last):
            store.setdefault(index, {})[subindex] = data
            self.apply(index, subindex, data)

    def read(self, index: int, subindex: int, sampled=None) -> bytes:
        """A mapped object's bytes for a TPDO: the live ones (on_read, `sampled` its actual values)
        encoded at once, the rest from the store (LocalNode.get_data)."""
        encode = self._live.get(index)
        if encode is None:
            return self.node.get_data(index, subindex)
        return encode(self.on_read(index, subindex, None, sampled))

    def send(self, cob_id: int, data: bytes) -> None:
        """A TPDO onto the bus (the injected faults cut or garble the first TPDO's)."""
        if self.silent:
            return
        if cob_id == self.pdos.tpdos[0].cob_id and self.truncate > 0:
            self.truncate -= 1
            data = data[:3]
        elif cob_id == self.pdos.tpdos[0].cob_id and self.corrupt > 0:
            self.corrupt -= 1
            data = bytes(random.getrandbits(8) for _ in data)
        try:
            self.em.network.send_message(cob_id, data)
        except can.CanError:
            pass

    def events(self, now: float) -> float | None:
        """The event-driven TPDOs due now (emulated.pdo); the next instant one may fall due."""
        if self.silent or not self.operational:
            return None
        return self.pdos.events(now, self.read, self.send)

    def check_following_error(self, now: float) -> None:
        if not self.dev.powered:
            self.fe_since = None
            self.em.revision += self.dev.following_error
            self.dev.following_error = False
            return
        window, timeout = self.fe_limits
        error = self.scaling.rad_to_inc(self.em.arm.demand(self.joint)) - self.actual_inc() + self.fe_offset_inc
        if (abs(error) > window) != self.dev.following_error:
            self.em.revision += 1     # the statusword's bit 13
        if abs(error) > window:
            self.dev.following_error = True
            self.fe_since = now if self.fe_since is None else self.fe_since
            if now - self.fe_since >= timeout:
                self.fault(0x8611, 0x20)
        else:
            self.dev.following_error = False
            self.fe_since = None


@dataclass
class _Answer:
    """An answer to a SYNC sampled ahead (Epos4Emulator._sample)."""

    revision: int                 # the emulator's revision it was sampled at
    steps: int                    # the plant's steps then
    sampled: tuple                # the drives' actual values (q, qd, effort)
    frames: list                  # (drive, its due synchronous TPDOs as (Pdo, data))
    count: int                    # frames in all
    send: Callable[[], None]      # sends them, encoded, lowest COB-ID first

    def holds(self, em: "Epos4Emulator") -> bool:
        """Nothing changed since: no revision, no plant step, no fault to inject into a frame."""
        return (self.revision == em.revision and self.steps == em.arm.steps
                and not any(d.truncate or d.corrupt for d in em.drives))


class Epos4Emulator:
    """N CiA 402 drives (EPOS4 object dictionary) on `bus`, moving one EmulatedArm.

    ft: an optional NetFtServer fed with the sensor wrench after each plant step.
    """

    profile = "epos4"
    FAULTS = {"emcy": ("code", "register"), "heartbeat_loss": (), "bus_error": ("count",), "truncated": ("count",),
              "corrupt": ("count",), "following_error": ("offset_rad",), "device_type": ("value",),
              "identity": ("value",), "error_history": ("code",), "pdo_mapping": (), "heartbeat_silent": (),
              "encoder_offset": ("offset_rad",)}
    """The drive faults inject takes and the keys of each (emulated.profiles)."""

    @classmethod
    def build(cls, bus: can.BusABC, arm: EmulatedArm, scalings: list[JointScaling], ft: NetFtServer | None = None,
              *, node_ids=None, watchdog_s: float | None = None, heartbeat_ms: int = 0) -> "Epos4Emulator":
        """emulated.profiles.build_emulator's entry: node ids 1..n unless given. watchdog_s is the
        myRIO's: an EPOS4 watches the master's heartbeat instead, as the master sets up (0x1016)."""
        return cls(bus, arm, node_ids or list(range(1, arm.n + 1)), scalings, ft, heartbeat_ms=heartbeat_ms)

    def __init__(self, bus: can.BusABC, arm: EmulatedArm, node_ids, scalings: list[JointScaling],
                 ft: NetFtServer | None = None, *, heartbeat_ms: int = 0):
        """heartbeat_ms: each drive's 0x1017 at power-up (as saved in a drive's memory), its
        heartbeat sent from then on; 0: none until the master sets it."""
        if len(node_ids) != arm.n or len(scalings) != arm.n:
            raise ValueError(f"the arm has {arm.n} joints: need as many node ids and scalings")
        self.arm = arm
        self.scalings = list(scalings)   # the drives' own: `encoder_offset` moves one drive's zero
        self.ft = ft
        self.network = canopen.Network(bus)
        p = arm.plant
        self.sampled = (p.q.copy(), p.qd.copy(), p.effort.copy())   # the actual values at the last SYNC
        self.drives = [_EmulatedEpos4(self, j, node_id, heartbeat_ms) for j, node_id in enumerate(node_ids)]
        for d in self.drives:
            self.network.add_node(d.node)
            self.network.unsubscribe(d.node.sdo.rx_cobid, d.node.sdo.on_request)
            self.network.subscribe(d.node.sdo.rx_cobid, d.on_sdo_request)
            self.network.subscribe(0, d.on_nmt)
        self.network.subscribe(0x80, self.on_sync)
        self.revision = 0             # bumped by what may change a TPDO between two SYNCs (on_sync)
        self._answer: _Answer | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._supervisor = threading.Thread(target=self._supervise, name="emulator-supervisor", daemon=True)

    def start(self) -> "Epos4Emulator":
        self.network.connect()
        reception = Reception(self.network, self.network.bus, self.network.listeners, on_data=self.network.notify)
        reception.stop_thread()          # connect's Notifier: a ReceiveThread in its place (drives.base)
        reception.start_thread()
        for d in self.drives:
            d.node.nmt.state = "INITIALISING"      # boot-up message
            d.node.nmt.state = "PRE-OPERATIONAL"
        self._supervisor.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._supervisor.is_alive():
            self._supervisor.join(1.0)
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def on_master_heartbeat(self, can_id, data, timestamp) -> None:
        now = time.monotonic()
        for d in self.drives:
            if d.master_hb and 0x700 + d.master_hb[0] == can_id:
                d.master_hb_t = now

    def on_sync(self, can_id, data, timestamp) -> None:
        """SYNC k: sample (F/T, following error) and send the TPDOs first, then let the RPDOs
        received before it take effect (controlword, target), latch the targets and integrate
        the plant to the next SYNC (emulated.arm). A SYNC taken a period after it came is
        counted (EmulatedArm.count_late). A drive samples at the SYNC and then acts on
        what it latched, so TPDO1 carries the state from before SYNC k's controlword: the master
        sees a transition one SYNC after it asked for it.

        The answer to SYNC k is sampled and encoded at the end of SYNC k-1's work, once the plant
        holds SYNC k's state (`_sample`), and sent as it is unless something changed it since (a
        write taking effect, a fault, the following-error bit, NMT, an injected fault:
        `revision`; a plant held for a late SYNC): a real drive answers within microseconds, and
        sampling at the SYNC would put the sampling's Python between it and the feedback
        (bench/RESULTS.md, "Per-frame costs of the EPOS4 master and emulator")."""
        t0 = time.perf_counter()
        self.arm.count_late(timestamp)
        with self._lock:
            now = time.monotonic()
            self.arm.catch_up(timestamp)
            for d in self.drives:
                d.check_following_error(now)
            answer, self._answer = self._answer, None
            ready = answer is not None and answer.holds(self)
            if not ready:
                answer = self._sample()
            self.sampled = answer.sampled
            frames = []   # every drive's TPDOs, sent as CAN arbitration orders them: lowest COB-ID first
            for d, due in answer.frames:
                d.pdos.on_sync(now, d.read, lambda cob_id, data, d=d: frames.append((cob_id, d, data)), due)
            if self.ft is not None:
                self.ft.update()
            try:
                if ready and len(frames) == answer.count:
                    answer.send()
                else:       # fresh, faults injected into a frame, or event-driven TPDOs too
                    with burst(self.network.bus):    # one datagram on the emulated bus (udp_can)
                        for cob_id, d, data in sorted(frames, key=lambda f: f[0]):
                            d.send(cob_id, data)
            except can.CanError:
                pass
            for d in self.drives:
                if d.operational and not d.silent:
                    d.write(d.pdos.synchronous_writes())
            targets = [self.scalings[d.joint].inc_to_rad(d.target) for d in self.drives]
            enabled = [d.dev.powered and d.mode() == 8 and not d.silent for d in self.drives]
            self.arm.latch(targets, enabled)
            self.arm.advance()
            self._answer = self._sample()
        self.arm.work_s.append(time.perf_counter() - t0)

    def _sample(self) -> "_Answer":
        """The answer to the next SYNC as the plant's state now gives it: actual values, the F/T
        sample (staged), each drive's synchronous TPDOs and their datagram."""
        p = self.arm.plant
        sampled = (p.q.copy(), p.qd.copy(), p.effort.copy())
        if self.ft is not None:
            self.ft.stage(self.arm.raw_wrench)
        frames = [(d, d.pdos.sync_frames(functools.partial(d.read, sampled=sampled), sampled))
                  for d in self.drives if d.operational and not d.silent]
        wire = sorted((pdo.cob_id, data) for _, due in frames for pdo, data in due)
        return _Answer(self.revision, self.arm.steps, sampled, frames, len(wire), prepared(self.network.bus, wire))

    def _supervise(self) -> None:
        """The master's heartbeat (0x1016) and the event-driven TPDOs (a changed value, inhibit
        time, event timer): every LOOK_S while a drive has an event-driven TPDO (a change has to
        be seen), else at the next instant a heartbeat may be overdue or a timer run out, WATCH_S
        at most (each look wakes a CPU)."""
        wait = LOOK_S
        while not self._stop.wait(wait):
            now = time.monotonic()
            wait = WATCH_S
            with self._lock:
                for d in self.drives:
                    for due in (self._watch_master(d, now), d.events(now)):
                        if due is not None:
                            wait = min(wait, max(due - now, 0.0005))
                    if d.operational and not d.silent and d.pdos.event_tpdos:
                        wait = min(wait, LOOK_S)

    @staticmethod
    def _watch_master(d: _EmulatedEpos4, now: float) -> float | None:
        """Fault drive d once the master's heartbeat is overdue (seen twice, HEARTBEAT_CONFIRM_S
        apart: a stalled process must first let its receive thread drain the heartbeats that did
        arrive); the next instant to look again (None: nothing watched)."""
        if d.silent or d.master_hb is None or d.node.nmt.state != "OPERATIONAL":
            return None
        if d.master_hb_t is None:
            d.master_hb_t = now
        elif now - d.master_hb_t > d.master_hb[1] and d.dev.state != "FAULT":
            if d.hb_suspect is not None and now - d.hb_suspect >= HEARTBEAT_CONFIRM_S:
                d.fault(0x8130, 0x10)
                d.hb_suspect = None
                return None
            if d.hb_suspect is None:
                d.hb_suspect = now
            return d.hb_suspect + HEARTBEAT_CONFIRM_S
        d.hb_suspect = None
        deadline = d.master_hb_t + d.master_hb[1]
        return deadline + 0.0005 if deadline > now else None   # just past it: overdue then

    def move_by_hand(self, q) -> None:
        """The arm moved by hand to `q` (rad, EmulatedArm.move_by_hand), the drives disabled: the
        position actual values read at once as a real drive's encoder would (the sample is taken
        again, no SYNC needed). ValueError while a drive is powered: a powered axis holds."""
        with self._lock:
            if any(d.dev.powered for d in self.drives):
                raise ValueError("a drive is powered: its axis cannot be moved by hand")
            self.arm.move_by_hand(q)
            p = self.arm.plant
            self.sampled = (p.q.copy(), p.qd.copy(), p.effort.copy())
            self._answer = None
            self.revision += 1

    # --- fault injection ---------------------------------------------------------------
    def inject(self, kind: str, joint: int = 0, **kw) -> None:
        d = self.drives[joint]
        with self._lock:
            self.revision += 1
            if kind == "emcy":
                d.fault(int(kw.get("code", 0x2310)), int(kw.get("register", 0x02)))
            elif kind == "heartbeat_loss":
                d.silent = True
                d.node.nmt.stop_heartbeat()
                self.network.unsubscribe(d.node.sdo.rx_cobid, d.on_sdo_request)
            elif kind == "bus_error":
                for _ in range(int(kw.get("count", 10))):
                    self.network.bus.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))
            elif kind == "truncated":
                d.truncate = int(kw.get("count", 1))
            elif kind == "corrupt":
                d.corrupt = int(kw.get("count", 1))
            elif kind == "following_error":
                d.fe_offset_inc = d.scaling.rad_to_inc(float(kw.get("offset_rad", 0.5))) - d.scaling.rad_to_inc(0.0)
            elif kind == "device_type":
                d.reads[0x1000, 0] = int(kw.get("value", 0x00020191))
            elif kind == "identity":
                d.reads[0x1018, 1] = int(kw.get("value", 0x00000123))
            elif kind == "error_history":
                d.record_error(int(kw.get("code", 0x2310)))
            elif kind == "pdo_mapping":
                d.reads.update({(index, None): ABORT_NOT_IN_OD for index in MISSING_PDO})
            elif kind == "heartbeat_silent":
                d.node.nmt.stop_heartbeat()
            elif kind == "encoder_offset":
                sc = self.scalings[joint]
                self.scalings[joint] = dataclasses.replace(sc, offset_rad=sc.offset_rad - float(kw.get("offset_rad", 0.5)))
            else:
                inject_ft(self.ft, kind, kw)
