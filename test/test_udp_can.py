"""avic_udp (avic_hw_bridge.udp_can): the emulated bus between processes, frames round-trip,
a bus never reads its own frames (the kernel drops them), and only interface-local groups are opened."""
import select
import socket
import sys
import threading

import can
import pytest
from avic_hw_bridge.hardware import BusConfig
from avic_hw_bridge.drives.base import Reception
from avic_hw_bridge.udp_can import FRAME, TAG_BYTES, UdpCanBus, burst, prepared, receive

GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:7465"


def _free_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return s.getsockname()[1]


@pytest.fixture
def pair():
    port = _free_port()
    a, b = UdpCanBus(GROUP, port=port), UdpCanBus(GROUP, port=port)
    yield a, b
    a.shutdown()
    b.shutdown()


FRAMES = [
    can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),                          # SYNC
    can.Message(arbitration_id=0x201, data=bytes([0x0F, 0, 0x10, 0x27, 0, 0]), is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE01, data=bytes(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0, is_error_frame=True, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x181, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                error_state_indicator=True, is_extended_id=False),
]


def test_frames_arrive_whole_and_in_order_at_the_other_bus_only(pair):
    a, b = pair
    for msg in FRAMES:
        a.send(msg)
    got = [b.recv(1.0) for _ in FRAMES]
    assert all(m is not None for m in got)
    for sent, m in zip(FRAMES, got):
        assert sent.equals(m, timestamp_delta=None, check_channel=False, check_direction=False), (sent, m)
        assert m.timestamp > 0
    assert b.recv(0.05) is None
    assert a.recv(0.05) is None            # its own six frames are not returned


@pytest.mark.skipif(sys.platform != "linux", reason="a socket filter (classic BPF) is Linux's")
def test_own_datagrams_never_reach_the_socket_and_foreign_ones_do(pair):
    a, b = pair
    a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    with burst(a):
        a.send(can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False))
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    assert [m.arbitration_id for m in (b.recv(1.0) for _ in range(3))] == [0x080, 0x201, 0x080]
    assert select.select([a.fileno()], [], [], 0.2)[0] == []      # no wake-up for its own datagrams
    b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
    assert select.select([a.fileno()], [], [], 1.0)[0] == [a.fileno()]
    assert select.select([b.fileno()], [], [], 0.2)[0] == []
    assert a.recv(1.0).arbitration_id == 0x181


def test_a_poll_skips_own_frames_to_the_next_foreign_one(pair):
    a, b = pair
    for i in range(3):
        a.send(can.Message(arbitration_id=0x200 + i, data=b"", is_extended_id=False))
    b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
    got = b.recv(1.0)                       # a's three are queued on b's socket, b's own is not
    assert [got.arbitration_id] == [0x200]
    assert a.recv(1.0).arbitration_id == 0x181
    for i in range(3):
        a.send(can.Message(arbitration_id=0x300 + i, data=b"", is_extended_id=False))
    assert b.recv(1.0).arbitration_id == 0x201     # b's queue: a's 0x201 and 0x202, then a's 0x300..
    assert a.recv(0.0) is None              # three own frames sent, none foreign: nothing, at once


def _routed(bus, timeout=1.0):
    """What udp_can.receive hands on from one read of `bus`: ('data', id, data, timestamp) and
    ('other', can.Message), in order."""
    out = []
    receive(bus, timeout, lambda i, d, t: out.append(("data", i, d, t)), lambda m: out.append(("other", m)))
    return out


def test_receive_hands_a_datagrams_data_frames_on_as_a_networks_notify_takes_them(pair):
    a, b = pair
    with burst(a):
        for msg in FRAMES:
            a.send(msg)
    got = _routed(b)
    assert [g[0] for g in got] == ["data", "data", "data", "other", "other", "data"]
    data = [g for g in got if g[0] == "data"]
    assert [(i, bytes(d)) for _, i, d, _ in data] == [(0x080, b""), (0x201, bytes([0x0F, 0, 0x10, 0x27, 0, 0])),
                                                      (0x1ABCDE01, bytes(range(8))), (0x181, bytes(range(64)))]
    assert all(type(d) is bytearray for _, _, d, _ in data)          # as a can.Message holds its data
    assert len({t for _, _, _, t in data}) == 1 and data[0][3] > 0     # the datagram's arrival time
    assert got[3][1].is_remote_frame and got[3][1].arbitration_id == 0x601
    assert got[4][1].is_error_frame
    assert _routed(b, 0.05) == []                                      # one datagram a read


def test_receive_on_another_bus_hands_on_one_frame_as_canopens_listener_would():
    bus = can.Bus(interface="virtual", channel="avic-receive", receive_own_messages=True)
    try:
        bus.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0, is_error_frame=True, data=b"", is_extended_id=False))
        first, second = _routed(bus), _routed(bus)
        assert first[0][:3] == ("data", 0x181, bytearray(b"\x01\x02")) and len(first) == 1
        assert second[0][0] == "other" and second[0][1].is_error_frame
        assert _routed(bus, 0.0) == []
    finally:
        bus.shutdown()


def test_a_handler_that_raises_is_logged_and_the_datagrams_other_frames_still_handed_on(pair, caplog):
    a, b = pair
    with burst(a):
        for cob_id in (0x181, 0x182, 0x183):
            a.send(can.Message(arbitration_id=cob_id, data=b"\x01", is_extended_id=False))
    seen = []

    def on_data(can_id, data, timestamp):
        seen.append(can_id)
        if can_id == 0x182:
            raise RuntimeError("a subscriber's bug")

    assert receive(b, 1.0, on_data, lambda m: None)
    assert seen == [0x181, 0x182, 0x183]
    assert "CAN reception: a receive handler raised" in caplog.text and "a subscriber's bug" in caplog.text


def test_a_receive_thread_logs_a_datagram_that_is_no_frame_and_goes_on(pair, caplog):
    a, b = pair

    class Holder:
        notifier = None

    got, holder = threading.Event(), Holder()
    reception = Reception(holder, b, [], on_data=lambda i, d, t: got.set())
    reception.start_thread()
    try:
        a._multicast.send(b"\x00" * TAG_BYTES)                     # no frame
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        assert got.wait(2.0)                                          # the thread read on
        assert holder.notifier.exception is None
        assert "CAN reception: not an avic_udp datagram" in caplog.text
    finally:
        reception.stop_thread()
    assert holder.notifier is None


def test_a_datagram_that_is_no_frame_is_an_operation_error(pair):
    a, b = pair
    tag = b"\x00" * TAG_BYTES
    for datagram in (tag, tag + bytes(FRAME.size - 1), tag + FRAME.pack(0x181, 0, 2, 3) + b"\x01\x02",
                     tag + FRAME.pack(0x181, 0, 9, 9) + bytes(9)):      # empty, cut, short data, dlc 9 without FD
        a._multicast.send(datagram)
        with pytest.raises(can.CanOperationError, match="not an avic_udp datagram"):
            b.recv(1.0)


def test_a_burst_goes_out_as_one_datagram_at_its_end_and_other_threads_frames_at_once(pair):
    a, b = pair
    frames = [can.Message(arbitration_id=0x201 + i, data=bytes([i] * 6), is_extended_id=False) for i in range(3)]
    frames.append(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    with burst(a):
        for msg in frames[:2]:
            a.send(msg)
        with burst(a):                           # nested: the outer block sends
            a.send(frames[2])
        assert b.recv(0.1) is None
        other = threading.Thread(target=a.send, args=(can.Message(arbitration_id=0x77F, data=b"\x05",
                                                                  is_extended_id=False),))
        other.start()
        other.join()
        assert b.recv(1.0).arbitration_id == 0x77F     # another thread's frame is not held
        a.send(frames[3])
        assert b.recv(0.1) is None
    got = [b.recv(1.0) for _ in frames]
    assert [m.arbitration_id for m in got] == [0x201, 0x202, 0x203, 0x080]
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in frames]
    assert len({m.timestamp for m in got}) == 1          # one datagram
    assert b.recv(0.05) is None


def test_burst_on_another_bus_sends_each_frame_as_it_comes():
    with can.Bus(interface="virtual", channel="udp-can-burst") as tx, \
            can.Bus(interface="virtual", channel="udp-can-burst") as rx:
        with burst(tx):
            tx.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
            assert rx.recv(1.0).arbitration_id == 0x80


def test_a_prepared_burst_goes_out_whole_at_each_call_on_avic_udp_and_frame_by_frame_elsewhere(pair):
    a, b = pair
    frames = [(0x181, bytes([0x37, 0x02, 1, 2, 3, 4])), (0x182, bytes(6)), (0x77F, b"\x05")]
    send = prepared(a, frames)
    assert b.recv(0.05) is None                     # encoded, not sent
    for _ in range(2):
        send()
        got = [b.recv(1.0) for _ in frames]
        assert [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) for m in got] == \
            [(i, d, len(d), False) for i, d in frames]
        assert len({m.timestamp for m in got}) == 1     # one datagram
    assert b.recv(0.05) is None
    with can.Bus(interface="virtual", channel="udp-can-prepared") as tx, \
            can.Bus(interface="virtual", channel="udp-can-prepared") as rx:
        prepared(tx, frames)()
        assert [(m.arbitration_id, bytes(m.data)) for m in (rx.recv(1.0) for _ in frames)] == frames


@pytest.mark.parametrize("interface", ["avic_udp", "udp_multicast"])
def test_bus_config_opens_only_interface_local_groups(interface):
    for channel in ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "239.74.163.2"):
        with pytest.raises(ValueError, match="interface-local"):
            BusConfig(interface, channel).open()
    with pytest.raises(ValueError, match="IPv6 group"):
        BusConfig(interface, "can0").open()
    bus = BusConfig(interface, GROUP, 0, _free_port()).open()
    try:
        assert isinstance(bus, UdpCanBus) == (interface == "avic_udp")
    finally:
        bus.shutdown()


@pytest.mark.parametrize("config, words", [
    (BusConfig("avic_udp", GROUP, 1000000, 44045),
     f"emulated CAN bus over UDP multicast group {GROUP} port 44045 (avic_udp, this host only)"),
    (BusConfig("udp_multicast", GROUP, 0, 44045),
     f"CAN over UDP multicast group {GROUP} port 44045 (python-can udp_multicast, this host only)"),
    (BusConfig("socketcan", "can0", 1000000),
     "socketcan can0 (the bit rate set on the link: ip link set can0 type can bitrate N)"),
    (BusConfig("pcan", "PCAN_USBBUS1", 1000000), "pcan PCAN_USBBUS1 at 1000000 bit/s"),
    (BusConfig("pcan", "PCAN_USBBUS1", 0), "pcan PCAN_USBBUS1 at the interface's bit rate"),
    (BusConfig("virtual", "avic"), "python-can virtual bus 'avic' (this process only)")])
def test_bus_config_says_which_bus_in_words(config, words):
    """run_hw.sh showed the bus as `avic_udp:ff11:7079:...`."""
    assert config.describe() == words
