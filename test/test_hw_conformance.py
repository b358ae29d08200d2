"""Conformance: an independent CiA 402 master (test/cia402_master.py: public canopen API only, none
of servo_bridge's code) drives every emulated EPOS4 of a real `drive_emulator --profile epos4`
process, with the drive's own PDO defaults (event-driven, type 255) and with synchronous ones
(type 1): NMT, identity, device type, PDO discovery by SDO, CSP, enable, a ramp, quick stop,
disable. Before the emulator had CiA 301 PDO semantics the first case never got a statusword
TPDO and timed out enabling the drives.

Then the SDO side of CiA 301's PDO configuration: writable in PRE-OPERATIONAL in the standard
sequence, refused with the proper abort code otherwise (avic_hw_bridge.emulated.pdo).
"""
import socket
import time

import canopen
import cia402_master
import numpy as np
import pytest
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP
from canopen.sdo import SdoAbortedError
from ros_processes import RosProcessGroup

PERIOD_S = 0.01
RAMP_INC = 800          # increments over 0.5 s: 16 a period
STATES = ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCH ON DISABLED"]


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    """A canopen Network on the bus of one drive_emulator process (3 drives), for the module; the
    emulated arm moves one period per SYNC (lockstep), so that a SYNC the loaded machine delays
    delays the plant with it."""
    from avic_ros.env import free_domain_id

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    group = RosProcessGroup(free_domain_id(), tmp_path_factory.mktemp("conformance"))
    try:
        yield from _network(group, port)
    finally:
        group.stop_all()


def _network(group, port):
    emulator = group.start_module(
        "drive_emulator", "avic_hw_bridge.nodes.drive_emulator", "--scenario", "flat", "--rate", str(1 / PERIOD_S),
        "--set", "sensor.cutoff_hz=20", "--profile", "epos4", "--timing", "lockstep", "--interface", "udp_multicast",
        "--channel", DEFAULT_GROUP, "--port", str(port), "--netft-port", "0")
    emulator.wait_for_output(r"^READY", 60)
    network = canopen.Network()
    network.connect(interface="udp_multicast", channel=DEFAULT_GROUP, port=port)
    yield network
    network.disconnect()
    assert emulator.running(), emulator.stderr()[-2000:]


@pytest.mark.parametrize("synchronous", [False, True], ids=["drive-defaults", "synchronous"])
@pytest.mark.parametrize("node_id", [1, 2, 3])
def test_an_independent_master_takes_every_drive_through_csp(bus, node_id, synchronous):
    rep = cia402_master.run(bus, node_id, synchronous=synchronous, period_s=PERIOD_S, ramp_inc=RAMP_INC)
    assert rep.vendor_id == 0xFB and rep.device_type & 0xFFFF == cia402_master.PROFILE_402
    # the drive's defaults as discovered by SDO (or all set to 1): statusword + position in TPDO1
    kind = 1 if synchronous else 255
    assert rep.pdos == {"RPDO1": (kind, [0x6040, 0x607A]), "RPDO2": (kind, []), "TPDO1": (kind, [0x6041, 0x6064]),
                        "TPDO2": (kind, [0x606C, 0x6077])}
    assert rep.op_mode_display == 8 and rep.states == STATES and rep.nmt_end == "PRE-OPERATIONAL"
    # the ramp is followed one to two periods behind (the master's loop and the SYNC timer have
    # their own phases: an event-driven target takes effect at once and is sampled at the next
    # SYNC), two to three with synchronous RPDOs (they take effect at the SYNC after their
    # reception): so the median lag; a loaded machine delays single periods of the master's loop,
    # the SYNC timer or the drives (CI), so each lag within two periods more; at its end to one
    # increment
    slope = RAMP_INC // round(0.5 / PERIOD_S)
    lags = [target - actual for target, actual in rep.ramp[10:45]]
    periods = 3 if synchronous else 2
    assert (periods - 2) * slope - 2 <= np.median(lags) <= periods * slope + 2, str(lags)
    assert all(-2 <= lag <= (periods + 2) * slope + 2 for lag in lags), str(lags)
    assert abs(rep.ramp[-1][0] - rep.ramp[-1][1]) <= 1, rep.ramp[-5:]
    assert abs(rep.quick_stop_drift) <= 2


def _sdo_node(bus, node_id):
    node = bus.add_node(node_id, cia402_master.profile_dictionary(2, 2))
    node.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.05)
    return node


def _abort(fn) -> int:
    with pytest.raises(SdoAbortedError) as info:
        fn()
    return info.value.code


def test_pdo_parameters_follow_cia_301_sdo_rules(bus):
    node = _sdo_node(bus, 2)
    try:
        tpdo1, map1 = node.sdo[0x1800], node.sdo[0x1A00]
        cob_id = tpdo1[1].raw
        # a valid PDO: its mapping, its COB-ID and its inhibit time stay as they are
        assert _abort(lambda: map1[1].__setattr__("raw", 0x60640020)) == 0x06010000
        assert _abort(lambda: tpdo1[1].__setattr__("raw", cob_id + 1)) == 0x06090030
        assert _abort(lambda: tpdo1[3].__setattr__("raw", 10)) == 0x06090030
        assert _abort(lambda: tpdo1[2].__setattr__("raw", 252)) == 0x06090030     # RTR only: not offered
        # the standard sequence: invalidate, sub 0 to 0, entries, sub 0, validate
        tpdo1[1].raw = cob_id | 1 << 31
        tpdo1[3].raw = 10                                # 1 ms
        assert _abort(lambda: map1[1].__setattr__("raw", 0x60640020)) == 0x06010000   # sub 0 still 2
        map1[0].raw = 0
        assert _abort(lambda: map1[1].__setattr__("raw", 0x10000020)) == 0x06040041   # device type: no
        assert _abort(lambda: map1[1].__setattr__("raw", 0x70000020)) == 0x06020000   # no such object
        for sub in range(1, 4):
            map1[sub].raw = 0x60640020                   # 3 x 32 bits
        assert _abort(lambda: map1[0].__setattr__("raw", 3)) == 0x06040042         # 96 > 64 bits
        map1[3].raw = 0
        map1[1].raw, map1[2].raw = 0x60410010, 0x60640020
        map1[0].raw = 2
        tpdo1[1].raw = cob_id
        assert (tpdo1[3].raw, map1[0].raw, map1[1].raw) == (10, 2, 0x60410010)
        rpdo2 = node.sdo[0x1401]
        rpdo2[1].raw = rpdo2[1].raw | 1 << 31
        assert _abort(lambda: node.sdo[0x1601][1].__setattr__("raw", 0x60410010)) == 0x06040041  # read-only
        rpdo2[1].raw = rpdo2[1].raw & ~(1 << 31)
        # OPERATIONAL: nothing of it is writable (the present device state)
        node.nmt.state = "OPERATIONAL"
        time.sleep(0.05)
        assert _abort(lambda: tpdo1[2].__setattr__("raw", 1)) == 0x08000022
        assert _abort(lambda: node.sdo[0x1400][2].__setattr__("raw", 1)) == 0x08000022
        node.nmt.state = "PRE-OPERATIONAL"
        time.sleep(0.05)
        tpdo1[1].raw = cob_id | 1 << 31
        tpdo1[3].raw = 0
        tpdo1[1].raw = cob_id
    finally:
        del bus[2]
