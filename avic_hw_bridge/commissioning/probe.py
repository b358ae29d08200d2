"""What `avic hw check` reads from each drive, read only (pure, no ROS): `probe_epos4`, `probe_myrio`.

EPOS4 (any CiA 402 drive): SDO uploads of the objects CiA 301 and CiA 402 define, nothing
written; an NMT command only to a node whose heartbeat says STOPPED (where SDO is off), to enter
PRE-OPERATIONAL. Per node, each entry of the result says what it is:
  answers         the SDO upload of 0x1000 answered within the SDO time-out (a node that does not
                  answer costs that one time-out, no more)
  nmt_state       its NMT state, from its heartbeat (CiA 301 7.2.8.3.2.2), None without one
  device_type     0x1000: the low 16 bits the device profile (402 expected), the high 16 its type
  identity        0x1018: vendor-ID, product code, revision number, serial number (the values
                  are the vendor's; maxon's vendor-ID is 0x000000FB)
  versions        0x1008 device name, 0x1009 hardware version, 0x100A software version, each
                  optional in CiA 301 (None: the device has none). An EPOS4 keeps its firmware
                  and hardware versions in its own object 0x2003 as well, which is not read
                  (EPOS4's own, not CiA 301)
  error_register  0x1001 (CiA 301 bits: generic, current, voltage, ...)
  error_history   0x1003 (CiA 301 pre-defined error field), newest first, with the EMCY texts
                  of drives.epos4 (the codes of CiA 301/402; some are EPOS4's own, e.g. 0x8A80)
  emcy            the EMCYs that came while the check ran
  cia402_state    0x6041's CiA 402 state; csp_supported: 0x6502 bit 7 (cyclic synchronous
                  position, the mode the bridge runs)
  pdos            0x1400+/0x1600+ (RPDO) and 0x1800+/0x1A00+ (TPDO) of the PDOs the bridge uses
                  (drives.epos4.PDO_SET): COB-ID, transmission type, mapped objects, and whether
                  the bridge's mapping fits (the objects exist with room for its entries, and
                  each mapped object exists with the bridge's size)
  heartbeat       0x1017 producer time and the heartbeats that came while the check ran
  position        0x6064 as increments and as the joint angle through the bridge's scaling
                  (units.JointScaling), within the joint limits or not
`problems` holds one line per fault found. Nothing is enabled, nothing moves.

myRIO (docs/myrio_can_protocol.md): the protocol has no object to read; the check sends
setpoint sets with no flag set (ENABLE = QUICK_STOP = FAULT_RESET = 0: disabled, the joint held,
the target not tracked) and reads the feedback and telemetry frames that answer them: whether
each joint answers, frames rejected (CRC, length, ...), the status flags (fault, quick stop,
watchdog), the telemetry's fault code, the position as increments and joint angle within the
limits. What it cannot check: MYRIO_NOT_CHECKED.
"""
from __future__ import annotations

import logging
import threading
import time

import can
from canopen import objectdictionary as odlib
from canopen.nmt import NMT_STATES
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from avic_hw_bridge.commissioning.bus import open_network, position_actual
from avic_hw_bridge.drives import myrio
from avic_hw_bridge.drives.epos4 import (PDO_SET, MAXON_VENDOR_ID, build_object_dictionary, decode_state,
                                         describe_emcy, describe_register, emcy_text, unpack_emcy)

PROFILE_402 = 402
NMT_ENTER_PRE_OPERATIONAL = 0x80
CSP_BIT = 1 << 7                    # 0x6502 bit 7: cyclic synchronous position mode
ABORT_NOT_IN_OD = 0x06020000        # CiA 301 SDO abort: object does not exist
ABORT_NO_SUBINDEX = 0x06090011      # CiA 301 SDO abort: sub-index does not exist
HEARTBEAT_WAIT = 3                  # heartbeat periods the check listens for, at least,
HEARTBEAT_WAIT_MIN_S = 0.5          # and at least this long (a loaded host delays the frames it reads),
HEARTBEAT_WAIT_MAX_S = 3.0          # and at most this long
VERSIONS = {0x1008: "device name", 0x1009: "hardware version", 0x100A: "software version"}
MYRIO_NOT_CHECKED = ("identity, device type, versions, error history, PDO mapping and heartbeat: the myRIO "
                     "protocol has none of them (docs/myrio_can_protocol.md); its feedback stream is its heartbeat")
SET_INTERVAL_S = 0.01               # myRIO: between two setpoint sets of the check
PDO_BASE = {"RPDO": (0x1400, 0x1600), "TPDO": (0x1800, 0x1A00)}
COB_ID_INVALID = 1 << 31            # CiA 301: bit 31 of a PDO's COB-ID, the PDO does not exist / is off


class BusFailed(Exception):
    """The python-can interface failed under the check (a link down, an adapter gone)."""


class NoAnswer(Exception):
    """An SDO request that got no answer in the time-out."""


def open_bus(bus_cfg) -> can.BusABC:
    """bus_cfg.open() (a hardware.BusConfig); BusFailed when the interface cannot be opened
    (ValueError for a channel it refuses passes through: bad input)."""
    try:
        return bus_cfg.open()
    except (OSError, can.CanError) as exc:
        raise BusFailed(f"cannot be opened: {exc}") from None


def _sdo(node, index: int, sub: int = 0) -> bytes | None:
    """The bytes of `index`:`sub`; None when the device has no such object (SDO abort), NoAnswer
    when it does not answer."""
    try:
        return bytes(node.sdo.upload(index, sub))
    except SdoAbortedError:
        return None
    except SdoCommunicationError:
        raise NoAnswer(f"0x{index:04X}:{sub:02X}") from None


def _abort(node, index: int, sub: int = 0) -> int | None:
    """The abort code of an upload of `index`:`sub`, None when it answers (NoAnswer when silent)."""
    try:
        node.sdo.upload(index, sub)
        return None
    except SdoAbortedError as exc:
        return exc.code
    except SdoCommunicationError:
        raise NoAnswer(f"0x{index:04X}:{sub:02X}") from None


def _uint(data: bytes | None) -> int | None:
    return None if data is None else int.from_bytes(data, "little")


def _text(data: bytes | None) -> str | None:
    return None if data is None else data.rstrip(b"\0").decode("ascii", "replace")


class _Listener:
    """The heartbeats (0x700 + id) and EMCYs (0x80 + id) of the probed nodes while the check runs."""

    def __init__(self, network, node_ids):
        self.t0 = time.monotonic()
        self.heartbeats = {i: [] for i in node_ids}     # (time, state)
        self.emcy = {i: [] for i in node_ids}
        for i in node_ids:
            network.subscribe(0x700 + i, self._heartbeat)
            network.subscribe(0x80 + i, self._emcy)

    def _heartbeat(self, can_id, data, timestamp):
        if len(data) == 1:
            self.heartbeats[can_id - 0x700].append((time.monotonic(), data[0] & 0x7F))

    def _emcy(self, can_id, data, timestamp):
        try:
            code, register, _ = unpack_emcy(bytes(data))
        except ValueError:
            self.emcy[can_id - 0x80].append(f"EMCY of {len(data)} bytes (8 expected)")
            return
        self.emcy[can_id - 0x80].append(describe_emcy(code, register))

    def state(self, node_id: int) -> str | None:
        beats = self.heartbeats[node_id]
        return NMT_STATES.get(beats[-1][1], f"unknown ({beats[-1][1]})") if beats else None


def _pdo_report(node, kind: str, number: int, objects, sizes: dict, checked: dict) -> tuple[dict, str | None]:
    """What the drive holds for the bridge's `kind` `number`, and a problem line if the bridge's
    mapping `objects` does not fit (None if it does)."""
    comm, mapping = (base + number - 1 for base in PDO_BASE[kind])
    name = f"{kind}{number}"
    cob_id = _uint(_sdo(node, comm, 1))
    count = _uint(_sdo(node, mapping, 0))
    if cob_id is None or count is None:
        missing = " and ".join(f"0x{i:04X}" for i, v in ((comm, cob_id), (mapping, count)) if v is None)
        uses = f"it maps {_objects(objects)} there" if objects else "it switches it off"
        return {"exists": False}, f"{name}: {missing} not on the drive: the bridge's PDO set does not fit ({uses})"
    entries = [_uint(_sdo(node, mapping, sub)) for sub in range(1, count + 1)]
    held = {"exists": True, "cob_id": f"0x{cob_id & 0x7FF:03X}", "enabled": not cob_id & COB_ID_INVALID,
            "transmission_type": _uint(_sdo(node, comm, 2)),
            "mapping": [f"0x{e >> 16:04X}:{e >> 8 & 0xFF:02X}/{e & 0xFF}" for e in entries if e is not None]}
    why = []
    for sub in range(count + 1, len(objects) + 1):     # room for the bridge's entries
        if _abort(node, mapping, sub) in (ABORT_NO_SUBINDEX, ABORT_NOT_IN_OD):
            why.append(f"room for {sub - 1} mapped objects, the bridge maps {len(objects)}")
            break
    for index, sub in objects:                           # each mapped object, with the bridge's size
        if (index, sub) not in checked:
            data = _sdo(node, index, sub)
            checked[index, sub] = None if data is None else len(data)
        have, want = checked[index, sub], sizes[index, sub]
        if have is None:
            why.append(f"0x{index:04X}:{sub:02X} is not on the drive")
        elif have != want:
            why.append(f"0x{index:04X}:{sub:02X} has {have} bytes, the bridge maps {want}")
    if sum(sizes[o] for o in objects) > 8:
        why.append("the bridge's objects take more than 8 bytes")
    held["bridge_fits"] = not why
    held["bridge_mapping"] = [f"0x{i:04X}:{s:02X}/{8 * sizes[i, s]}" for i, s in objects]
    return held, (f"{name}: the bridge's mapping ({_objects(objects)}) does not fit: {'; '.join(why)}" if why else None)


def _objects(objects) -> str:
    return ", ".join(f"0x{i:04X}" for i, _ in objects)


def _probe_node(node, scaling, limits, listener: _Listener, vendor_id: int | None) -> dict:
    """Everything `node` answers (module docstring); problems one line each."""
    out: dict = {"node_id": node.id, "answers": False, "problems": []}
    problems = out["problems"]
    try:
        device_type = _uint(_sdo(node, 0x1000))
    except NoAnswer:
        if listener.state(node.id) != "STOPPED":
            seen = listener.state(node.id)
            problems.append(f"does not answer (no SDO answer in {node.sdo.RESPONSE_TIMEOUT:g} s"
                            + (f"; its heartbeat says {seen})" if seen else "; no heartbeat either)")
                            + ": check its power, node id, bit rate and the bus's termination")
            return out
        node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)   # SDO is off in STOPPED
        time.sleep(0.05)
        try:
            device_type = _uint(_sdo(node, 0x1000))
        except NoAnswer:
            problems.append("does not answer SDO, not even after NMT pre-operational (its heartbeat says STOPPED)")
            return out
        out["nmt_pre_operational_sent"] = True
    out["answers"] = True
    try:
        _probe_objects(node, device_type, scaling, limits, out, vendor_id)
    except NoAnswer as exc:
        problems.append(f"stopped answering: no SDO answer to {exc} in {node.sdo.RESPONSE_TIMEOUT:g} s")
    return out


def _probe_objects(node, device_type, scaling, limits, out: dict, vendor_id: int | None) -> None:
    problems = out["problems"]
    if device_type is None:
        problems.append("device type 0x1000 not readable: not a CiA 301 device")
    else:
        out["device_type"] = f"0x{device_type:08X}"
        if device_type & 0xFFFF != PROFILE_402:
            problems.append(f"device type 0x{device_type:08X}: device profile {device_type & 0xFFFF}, "
                            f"not CiA 402 (a drive has 402 in the low 16 bits: 0x....0192)")
    identity = {name: _uint(_sdo(node, 0x1018, sub))
                for sub, name in enumerate(("vendor_id", "product_code", "revision", "serial"), start=1)}
    out["identity"] = {k: None if v is None else f"0x{v:08X}" for k, v in identity.items()}
    if identity["vendor_id"] is None:
        problems.append("identity 0x1018 not readable (CiA 301 requires its vendor-ID)")
    elif vendor_id is not None and identity["vendor_id"] != vendor_id:
        problems.append(f"identity: vendor-ID 0x{identity['vendor_id']:08X}, expected 0x{vendor_id:08X}"
                        + (" (maxon, the EPOS4's)" if vendor_id == MAXON_VENDOR_ID else "")
                        + ": another device at this node id? (--vendor-id any accepts any CiA 402 drive)")
    out["versions"] = {name: _text(_sdo(node, index)) for index, name in VERSIONS.items()}
    register = _uint(_sdo(node, 0x1001))
    out["error_register"] = None if register is None else f"0x{register:02X}"
    statusword = _uint(_sdo(node, 0x6041))
    state = None if statusword is None else decode_state(statusword)
    out["cia402_state"] = state
    if register:
        problems.append(f"error now: {describe_register(register)}"
                        + (f", CiA 402 state {state}" if state else "") + ": see the error history, clear the "
                        "cause, then a fault reset (servo_bridge's enable does one)")
    elif state in ("FAULT", "FAULT REACTION ACTIVE"):
        problems.append(f"CiA 402 state {state} with error register 0")
    count = _uint(_sdo(node, 0x1003, 0))
    history = [] if count is None else [_uint(_sdo(node, 0x1003, sub)) for sub in range(1, count + 1)]
    out["error_history"] = None if count is None else [
        {"code": f"0x{e & 0xFFFF:04X}", "info": f"0x{e >> 16:04X}", "text": emcy_text(e & 0xFFFF)} for e in history
        if e is not None]
    if history:
        problems.append(f"error history 0x1003: {len(history)} entr{'y' if len(history) == 1 else 'ies'}, newest first: "
                        + ", ".join(emcy_text(e & 0xFFFF) for e in history if e is not None)
                        + " (write 0 to 0x1003:00 to clear it once the causes are gone)")
    modes = _uint(_sdo(node, 0x6502))
    out["csp_supported"] = None if modes is None else bool(modes & CSP_BIT)
    if modes is not None and not modes & CSP_BIT:
        problems.append(f"supported drive modes 0x6502 = 0x{modes:08X}: no cyclic synchronous position, the bridge's mode")
    od = build_object_dictionary(node.id)
    sizes = {(i, s): odlib.ODVariable.STRUCT_TYPES[od[i].data_type].size for _, _, objs in PDO_SET for i, s in objs}
    checked: dict = {}
    out["pdos"] = {}
    for kind, number, objects in PDO_SET:
        out["pdos"][f"{kind}{number}"], problem = _pdo_report(node, kind, number, objects, sizes, checked)
        if problem:
            problems.append(problem)
    out["heartbeat_producer_ms"] = _uint(_sdo(node, 0x1017))
    try:
        inc, rad = position_actual(node, scaling)
    except SdoAbortedError:
        problems.append("position actual 0x6064 not readable")
        return
    except SdoCommunicationError:
        raise NoAnswer("0x6064:00") from None
    out["position"] = {"inc": inc, "rad": rad}
    if scaling is None:
        out["position"]["joint"] = None
        return
    out["position"].update(limits_rad=[limits.q_min, limits.q_max], within=limits.q_min <= rad <= limits.q_max)
    if not limits.q_min <= rad <= limits.q_max:
        problems.append(f"position actual {inc} inc = {rad:.4f} rad, outside the joint's limits "
                        f"[{limits.q_min:g}, {limits.q_max:g}] rad: check offsets_rad, directions, counts_per_rev "
                        "and gear_ratio (avic hw calibrate), or move the joint into range by hand")


def _heartbeats(results: list[dict], listener: _Listener) -> None:
    """Listen for each answering node's heartbeats for HEARTBEAT_WAIT producer times from the start
    of the check (HEARTBEAT_WAIT_MIN_S .. HEARTBEAT_WAIT_MAX_S), then judge them."""
    periods = [r["heartbeat_producer_ms"] for r in results if r.get("heartbeat_producer_ms")]
    if periods:
        wait = min(max(HEARTBEAT_WAIT * max(periods) / 1000.0, HEARTBEAT_WAIT_MIN_S), HEARTBEAT_WAIT_MAX_S)
        until = listener.t0 + wait
        time.sleep(max(until - time.monotonic(), 0.0))
    waited = time.monotonic() - listener.t0
    for r in results:
        beats = listener.heartbeats[r["node_id"]]
        r["nmt_state"] = listener.state(r["node_id"])
        r["emcy"] = listener.emcy[r["node_id"]]
        if not r["answers"]:
            continue
        ms = r.get("heartbeat_producer_ms")
        gaps = [b - a for (a, _), (b, _) in zip(beats, beats[1:])]
        r["heartbeat"] = {"producer_ms": ms, "received": len(beats), "listened_s": round(waited, 3),
                          "interval_ms": round(1000 * sum(gaps) / len(gaps), 1) if gaps else None}
        if ms and not beats:
            r["problems"].append(f"heartbeat: 0x1017 = {ms} ms, but none came in {waited:.2f} s: the bridge "
                                 "would take the drive for lost")
        elif ms is None:
            r["problems"].append("heartbeat producer time 0x1017 not readable: the bridge supervises by heartbeat")


def probe_epos4(can_bus, setup, *, vendor_id: int | str | None = "maxon") -> list[dict]:
    """Every node id of `setup` (commissioning.bus.Setup) on the opened python-can `can_bus`, read
    only (module docstring); one result per node id. vendor_id: what 0x1018:1 must hold ('maxon':
    MAXON_VENDOR_ID; None: any). Shuts `can_bus` down; BusFailed if the interface fails."""
    vendor_id = MAXON_VENDOR_ID if vendor_id == "maxon" else vendor_id
    cfg = setup.drive_config()
    network, nodes = open_network(can_bus, setup.node_ids, setup.sdo_timeout_s)
    sdo_log = logging.getLogger("canopen.sdo.client")   # its line per time-out: the result says it
    level = sdo_log.level
    sdo_log.setLevel(logging.CRITICAL)
    try:
        listener = _Listener(network, setup.node_ids)
        results = []
        for i, node in enumerate(nodes):
            joint = i < setup.joints
            r = _probe_node(node, cfg.scalings[i] if joint else None, cfg.limits[i] if joint else None, listener,
                            vendor_id)
            r["joint"] = i + 1 if joint else None
            results.append(r)
        _heartbeats(results, listener)
    except can.CanError as exc:
        raise BusFailed(f"failed under the check: {exc}") from None
    finally:
        sdo_log.setLevel(level)
        network.disconnect()
    for r in results:
        r["ok"] = not r["problems"]
    return results


def probe_myrio(can_bus, setup, *, sets: int = 12) -> list[dict]:
    """The joints of `setup` on the opened `can_bus` (myRIO protocol): `sets` setpoint sets with
    no flag (disabled: the joints held, the targets not tracked), one every SET_INTERVAL_S (well
    inside the protocol's 50 ms setpoint watchdog), and the feedback and telemetry that answer
    them, waiting up to the SDO time-out for the last. One result per joint. Shuts `can_bus` down;
    BusFailed if the interface fails."""
    cfg = setup.drive_config()
    n, base = setup.joints, cfg.myrio_base_id
    lock = threading.Lock()
    seq = [0]
    feedback = [[] for _ in range(n)]
    telemetry = [[] for _ in range(n)]
    rejected = [{} for _ in range(n)]
    last_set = threading.Event()     # every joint answered the last set

    def on_message(msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        rel = msg.arbitration_id - base
        for first, decode, into in ((myrio.FEEDBACK, myrio.decode_feedback, feedback),
                                    (myrio.TELEMETRY, myrio.decode_telemetry, telemetry)):
            if first <= rel < first + n:
                try:
                    frame = decode(msg.arbitration_id, msg.data, base, n)
                except myrio.FrameError as exc:
                    counts = rejected[rel - first]
                    counts[exc.reason] = counts.get(exc.reason, 0) + 1
                    return
                with lock:
                    if frame.seq != seq[0] & 0xFF:     # an answer to an earlier set, late: not counted
                        return
                    into[frame.joint].append(frame)
                    if seq[0] == sets and all(f and f[-1].seq == sets & 0xFF for f in feedback):
                        last_set.set()

    notifier = can.Notifier(can_bus, [on_message], 0.05)
    try:
        for _ in range(sets):
            with lock:
                seq[0] += 1
            for j in range(n):
                can_id, data = myrio.encode_setpoint(myrio.Setpoint(j, seq[0] & 0xFF, 0, 0, 0), base)
                can_bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            if seq[0] < sets:
                time.sleep(SET_INTERVAL_S)
        last_set.wait(setup.sdo_timeout_s)
    except can.CanError as exc:
        raise BusFailed(f"failed under the check: {exc}") from None
    finally:
        notifier.stop()
        can_bus.shutdown()
    results = []
    for j in range(n):
        problems = []
        r = {"node_id": None, "joint": j + 1, "ids": {"setpoint": f"0x{base + myrio.SETPOINT + j:03X}",
                                                       "feedback": f"0x{base + myrio.FEEDBACK + j:03X}",
                                                       "telemetry": f"0x{base + myrio.TELEMETRY + j:03X}"},
             "answers": bool(feedback[j]), "feedback_frames": len(feedback[j]), "setpoint_sets": sets,
             "telemetry_frames": len(telemetry[j]), "rejected": rejected[j], "problems": problems}
        if rejected[j]:
            problems.append("frames rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected[j].items()))
                            + " (docs/myrio_can_protocol.md, Integrity)")
        if not feedback[j]:
            problems.insert(0, f"does not answer: no valid feedback 0x{base + myrio.FEEDBACK + j:03X} to {sets} "
                               "setpoint sets: check the myRIO program, myrio_base_id and the bit rate")
            results.append(r)
            continue
        fb = feedback[j][-1]
        r["status"] = myrio.describe_status(fb.status)
        if fb.status & (myrio.ST_FAULT | myrio.ST_WATCHDOG | myrio.ST_QUICK_STOP):
            problems.append(f"{r['status']}: a FAULT_RESET setpoint clears it (servo_bridge's enable sends one)")
        if telemetry[j]:
            code = telemetry[j][-1].fault_code
            r["fault_code"] = code
            if code:
                problems.append(f"fault code {code} ({myrio.FAULT_CODES.get(code, 'unknown')})")
        sc, lim = cfg.scalings[j], cfg.limits[j]
        rad = sc.inc_to_rad(fb.position)
        r["position"] = {"inc": fb.position, "rad": rad, "limits_rad": [lim.q_min, lim.q_max],
                         "within": lim.q_min <= rad <= lim.q_max}
        if not r["position"]["within"]:
            problems.append(f"position actual {fb.position} inc = {rad:.4f} rad, outside the joint's limits "
                            f"[{lim.q_min:g}, {lim.q_max:g}] rad: check offsets_rad, directions, counts_per_rev "
                            "and gear_ratio (avic hw calibrate), or move the joint into range by hand")
        results.append(r)
    for r in results:
        r["ok"] = not r["problems"]
    return results

