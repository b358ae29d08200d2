"""An independent CiA 402 master, for conformance tests of the emulated drives.

It uses only python canopen's public API (Network, RemoteNode, BaseNode402, their SDO, PDO, NMT
and SYNC services) and the object numbers of CiA 301 and CiA 402, with an object dictionary of
its own (`profile_dictionary`): nothing of servo_bridge's code (avic_hw_bridge.drives), so that
it sees the emulator as any master would. It configures nothing the profiles do not require:
the heartbeat it supervises, the mode of operation and its interpolation period; optionally
(`synchronous`) the transmission types of every PDO to 1.

`run(network, node_id, ...)` takes one drive through NMT, identity, device type, PDO discovery
by SDO, CSP, enable, a ramp, quick stop and disable, and returns what it saw (`Report`).

The bus echoes the master's own frames (python-can udp_multicast): canopen would take its own
RPDOs for received ones (and then stop sending the controlword), so the master unsubscribes
them, as any master on such a bus must.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import canopen
from canopen import objectdictionary as odlib
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError

U8, U16, U32, I8, I16, I32 = (odlib.UNSIGNED8, odlib.UNSIGNED16, odlib.UNSIGNED32, odlib.INTEGER8,
                              odlib.INTEGER16, odlib.INTEGER32)
PROFILE_402 = 402
CSP = "CYCLIC SYNCHRONOUS POSITION"
MAX_PDOS = 4
HEARTBEAT_S = 0.05   # the producer heartbeat time the master sets (0x1017, 50 ms)
NMT_ANSWER_S = 1.0   # how long a drive has to report an NMT state the master commanded


def _var(name, index, subindex, data_type, access="rw"):
    v = odlib.ODVariable(name, index, subindex)
    v.data_type, v.access_type = data_type, access
    return v


def _record(od, name, index, members):
    rec = odlib.ODRecord(name, index)
    rec.add_member(_var("Highest sub-index supported", index, 0, U8, "ro"))
    for sub, (mname, dtype) in members.items():
        rec.add_member(_var(mname, index, sub, dtype))
    od.add_object(rec)


def profile_dictionary(rpdos: int = 0, tpdos: int = 0) -> canopen.ObjectDictionary:
    """The CiA 301 / 402 objects this master uses, with `rpdos` / `tpdos` PDOs (as discovered)."""
    od = canopen.ObjectDictionary()
    for name, index, dtype, access in [
        ("Device type", 0x1000, U32, "ro"), ("Error register", 0x1001, U8, "ro"),
        ("Producer heartbeat time", 0x1017, U16, "rw"), ("Controlword", 0x6040, U16, "rw"),
        ("Statusword", 0x6041, U16, "ro"), ("Modes of operation", 0x6060, I8, "rw"),
        ("Modes of operation display", 0x6061, I8, "ro"), ("Position actual value", 0x6064, I32, "ro"),
        ("Velocity actual value", 0x606C, I32, "ro"), ("Torque actual value", 0x6077, I16, "ro"),
        ("Target position", 0x607A, I32, "rw"), ("Supported drive modes", 0x6502, U32, "ro"),
    ]:
        od.add_object(_var(name, index, 0, dtype, access))
    _record(od, "Identity object", 0x1018, {1: ("Vendor-ID", U32), 2: ("Product code", U32),
                                             3: ("Revision number", U32), 4: ("Serial number", U32)})
    _record(od, "Interpolation time period", 0x60C2, {1: ("Interpolation time period value", U8),
                                                       2: ("Interpolation time index", I8)})
    mapping = {sub: (f"Mapping entry {sub}", U32) for sub in range(1, 9)}
    for n in range(rpdos):
        _record(od, f"RPDO{n + 1} communication parameter", 0x1400 + n, {1: ("COB-ID", U32), 2: ("Transmission type", U8)})
        _record(od, f"RPDO{n + 1} mapping parameter", 0x1600 + n, mapping)
    for n in range(tpdos):
        _record(od, f"TPDO{n + 1} communication parameter", 0x1800 + n,
                {1: ("COB-ID", U32), 2: ("Transmission type", U8), 3: ("Inhibit time", U16), 5: ("Event timer", U16)})
        _record(od, f"TPDO{n + 1} mapping parameter", 0x1A00 + n, mapping)
    for index in (0x1600, 0x1A00):
        for n in range(rpdos if index == 0x1600 else tpdos):
            od[index + n][0].access_type = "rw"      # the number of mapped objects
    return od


@dataclass
class Report:
    node_id: int
    vendor_id: int = 0
    product_code: int = 0
    device_type: int = 0
    pdos: dict = field(default_factory=dict)       # 'RPDO1' -> (transmission type, [mapped indices])
    op_mode_display: int = 0
    states: list = field(default_factory=list)     # CiA 402 states reached, in order
    ramp: list = field(default_factory=list)       # (target, position actual) per period, increments
    quick_stop_drift: int = 0                      # increments moved while in QUICK STOP ACTIVE
    nmt_end: str = ""


def _discover(network: canopen.Network, node_id: int) -> tuple[int, int]:
    """The number of RPDOs and TPDOs the device has: their communication objects, read by SDO
    until one does not exist."""
    probe = network.add_node(node_id, profile_dictionary())
    counts = []
    for base in (0x1400, 0x1800):
        n = 0
        while n < MAX_PDOS:
            try:
                probe.sdo.upload(base + n, 1)
            except SdoAbortedError:
                break
            n += 1
        counts.append(n)
    del network[node_id]
    return counts[0], counts[1]


def run(network: canopen.Network, node_id: int, *, synchronous: bool = False, period_s: float = 0.01,
        ramp_inc: int = 800, ramp_s: float = 0.5) -> Report:
    """One drive from PRE-OPERATIONAL to a ramp in CSP and back (module docstring). period_s:
    the SYNC period and the interpolation period (whole ms)."""
    rep = Report(node_id)
    rpdos, tpdos = _discover(network, node_id)
    node = BaseNode402(node_id, profile_dictionary(rpdos, tpdos))
    network.add_node(node)
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x1017].raw = round(HEARTBEAT_S * 1000)
    node.nmt.wait_for_heartbeat(1.0)
    rep.vendor_id, rep.product_code = node.sdo[0x1018][1].raw, node.sdo[0x1018][2].raw
    rep.device_type = node.sdo[0x1000].raw
    node.pdo.read()
    if synchronous:
        for pdo in [*node.rpdo.values(), *node.tpdo.values()]:
            if pdo.enabled:
                pdo.trans_type = 1
        node.pdo.save()
    node.setup_402_state_machine(read_pdos=False)
    rpdo = node.rpdo_pointers[0x607A].pdo_parent
    for pdo in node.rpdo.values():
        if pdo.enabled:
            network.unsubscribe(pdo.cob_id, pdo.on_message)      # our own frames, echoed
    rep.pdos = {f"{kind}{n}": (pdo.trans_type, [var.index for var in pdo])
                for kind, maps in (("RPDO", node.rpdo), ("TPDO", node.tpdo))
                for n, pdo in maps.items() if pdo.enabled}
    if not node.is_op_mode_supported(CSP):
        raise AssertionError(f"node {node_id}: CSP not supported (0x6502 = 0x{node.sdo[0x6502].raw:08X})")
    node.op_mode = CSP
    node.sdo[0x60C2][1].raw, node.sdo[0x60C2][2].raw = round(period_s * 1000), -3
    rep.op_mode_display = node.sdo[0x6061].raw
    network.sync.start(period_s)
    try:
        node.nmt.state = "OPERATIONAL"
        if synchronous:
            rpdo.start(period_s)
        time.sleep(5 * period_s)                       # a first sample of the actual values
        start = node.sdo[0x6064].raw
        _set_target(node, rpdo, start)
        for state in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"):
            node.state = state
            rep.states.append(node.state)
        steps = round(ramp_s / period_s)
        for k in range(1, steps + round(0.3 / period_s)):
            target = start + ramp_inc * min(k, steps) // steps
            _set_target(node, rpdo, target)
            time.sleep(period_s)
            rep.ramp.append((target, node.tpdo_values[0x6064]))
        node.state = "QUICK STOP ACTIVE"
        rep.states.append(node.state)
        held = node.tpdo_values[0x6064]
        time.sleep(20 * period_s)
        rep.quick_stop_drift = node.tpdo_values[0x6064] - held
        node.state = "SWITCH ON DISABLED"
        rep.states.append(node.state)
    finally:
        if synchronous:
            rpdo.stop()
        network.sync.stop()
    node.nmt.state = "PRE-OPERATIONAL"
    # Heartbeats sent before the drive took the command still say OPERATIONAL: its answer is the
    # first one that does not, within NMT_ANSWER_S.
    deadline = time.monotonic() + NMT_ANSWER_S
    while (node.nmt.wait_for_heartbeat(max(deadline - time.monotonic(), HEARTBEAT_S)) == "OPERATIONAL"
           and time.monotonic() < deadline):
        pass
    rep.nmt_end = node.nmt.state
    node.sdo[0x1017].raw = 0
    del network[node_id]
    return rep


def _set_target(node: BaseNode402, rpdo, inc: int) -> None:
    """The target position in its RPDO: sent now if the RPDO is event-driven, else by its
    periodic transmission (synchronous: it takes effect at the next SYNC)."""
    node.rpdo_pointers[0x607A].raw = inc
    if not rpdo.is_periodic:
        rpdo.transmit()
