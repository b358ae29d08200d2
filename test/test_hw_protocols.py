"""Codecs and tables: the myRIO frames (docs/myrio_can_protocol.md), CiA 402 both sides, EMCY."""
import pytest
from canopen.profiles.p402 import State402

from avic_hw_bridge.drives import myrio as mp
from avic_hw_bridge.drives.epos4 import build_object_dictionary, controlword_towards, decode_state, describe_emcy
from avic_hw_bridge.emulated.epos4 import DEVICE_TRANSITIONS, STATUSWORD, Cia402Device


# --- myRIO protocol -----------------------------------------------------------------------
def test_crc8_sae_j1850_check_value():
    assert mp.crc8(b"123456789") == 0x4B


def test_setpoint_layout_matches_the_doc():
    can_id, data = mp.encode_setpoint(mp.Setpoint(2, 0x7F, mp.CMD_ENABLE, -2, 3))
    assert can_id == 0x112 and len(data) == 8
    assert data[:7] == bytes([0x7F, 0x11, 0xFE, 0xFF, 0xFF, 0x03, 0x00])
    assert data[7] == mp.crc8(bytes([0x12, 0x01]) + data[:7])


@pytest.mark.parametrize("kind", ["setpoint", "feedback", "telemetry"])
def test_round_trip_and_rejections(kind):
    frame = {"setpoint": mp.Setpoint(1, 200, mp.CMD_ENABLE | mp.CMD_QUICK_STOP, -123456, -500),
             "feedback": mp.Feedback(1, 200, mp.ST_ENABLED | mp.ST_SATURATED, 8_000_000, 32767),
             "telemetry": mp.Telemetry(1, 200, 1, -1500, 24000)}[kind]
    encode, decode = getattr(mp, f"encode_{kind}"), getattr(mp, f"decode_{kind}")
    can_id, data = encode(frame)
    assert decode(can_id, data, n_joints=3) == frame
    bad = bytearray(data)
    bad[3] ^= 0x01
    with pytest.raises(mp.FrameError) as exc:
        decode(can_id, bytes(bad), n_joints=3)
    assert exc.value.reason == "crc"
    with pytest.raises(mp.FrameError) as exc:
        decode(can_id, data[:7], n_joints=3)
    assert exc.value.reason == "length"
    with pytest.raises(mp.FrameError) as exc:
        decode(can_id + 5, data, n_joints=3)
    assert exc.value.reason == "id"
    with pytest.raises(mp.FrameError) as exc:      # the id is in the CRC: a frame moved to another id fails
        decode(can_id + 1, data, n_joints=3)
    assert exc.value.reason == "crc"


def test_version_and_ranges():
    can_id, data = mp.encode_setpoint(mp.Setpoint(0, 1, 0, 0, 0))
    body = bytes([data[0], 0x20 | data[1] & 0x0F]) + data[2:7]
    with pytest.raises(mp.FrameError) as exc:
        mp.decode_setpoint(can_id, body + bytes([mp.frame_crc(can_id, body)]))
    assert exc.value.reason == "version"
    with pytest.raises(ValueError):
        mp.encode_setpoint(mp.Setpoint(0, 1, 0, 1 << 23, 0))


def test_stale_feedback_is_rejected_and_counted():
    import can

    from avic_hw_bridge.units import JointLimits, JointScaling

    bus = mp.MyRioBus(can.Bus(interface="virtual", channel="stale-test"), [JointScaling()], [JointLimits(-1, 1, 1)],
                      1_000_000)
    try:
        bus.seq = 5
        for seq, expected in ((4, 1), (5, 1)):
            can_id, data = mp.encode_feedback(mp.Feedback(0, seq, mp.ST_ENABLED, 10, 0))
            bus.on_message(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            assert bus.rejected["stale"] == expected
        assert bus.feedback(0.0)[0].fresh
    finally:
        bus.bus.shutdown()


# --- CiA 402 ------------------------------------------------------------------------------
def test_device_statuswords_decode_to_their_state():
    for state, sw in STATUSWORD.items():
        assert decode_state(sw) == state
        assert decode_state(sw | 0x1000 | 0x2000 | 0x0080) == state


def test_device_table_agrees_with_canopens_master_table():
    """Every transition canopen's BaseNode402 commands leads the emulated drive where canopen expects."""
    automatic = {("NOT READY TO SWITCH ON", "SWITCH ON DISABLED"), ("START", "NOT READY TO SWITCH ON"),
                 ("FAULT REACTION ACTIVE", "FAULT")}
    for (src, dst), cw in State402.TRANSITIONTABLE.items():
        if (src, dst) in automatic:
            continue
        dev = Cia402Device()
        dev.state = src
        dev.controlword = 0
        dev.on_controlword(cw)
        assert dev.state == dst, (src, dst, hex(cw))
    assert all(dst in STATUSWORD for dst in DEVICE_TRANSITIONS.values())


def test_enable_path_and_fault_reset_edge():
    dev = Cia402Device()
    path = []
    while dev.state != "OPERATION ENABLED":
        dev.on_controlword(controlword_towards(dev.state))
        path.append(dev.state)
        assert len(path) < 5
    assert path == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]
    dev.fault(0x8611, 0x20)
    assert dev.state == "FAULT" and controlword_towards("FAULT") is None
    dev.on_controlword(0x0080)                 # edge from 0x000F: resets
    assert dev.state == "SWITCH ON DISABLED"
    dev.fault(0x2310, 0x02)
    dev.on_controlword(0x0080)                 # bit 7 already set: no edge, no reset
    assert dev.state == "FAULT"
    dev.on_controlword(0x0000)
    dev.on_controlword(0x0080)
    assert dev.state == "SWITCH ON DISABLED" and dev.error_code == 0


def test_object_dictionary_has_the_csp_objects():
    od = build_object_dictionary(3)
    for index in (0x6040, 0x6041, 0x6060, 0x6064, 0x6065, 0x606C, 0x607A, 0x60C2, 0x1016, 0x1017, 0x1400,
                  0x1600, 0x1800, 0x1A00, 0x6502):
        assert index in od
    assert od[0x1800][1].default == 0x183 and od[0x1401][1].default == 0x303


def test_emcy_description():
    assert describe_emcy(0x8611, 0x21) == "0x8611 following error (register 0x21: generic, device profile)"
    assert "overcurrent" in describe_emcy(0x2310, 0x03)
    assert "heartbeat" in describe_emcy(0x8130, 0x11)
    assert "device specific" in describe_emcy(0xFF42, 0x80)
