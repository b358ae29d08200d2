"""ATI Net F/T RDT: record codec, and NetFtClient against an emulated sensor on 127.0.0.1."""
import time

import numpy as np
import pytest

from avic_hw_bridge.emulated.netft import NetFtServer
from avic_hw_bridge.ft_sources import netft as rdt


def test_request_and_record_layout():
    assert rdt.encode_request(rdt.CMD_START_REALTIME, 0) == bytes.fromhex("1234000200000000")
    assert rdt.decode_request(bytes.fromhex("123400420000000a")) == (0x42, 10)
    raw = rdt.encode_record(7, 9, 0, [1_000_000, -2_500_000, 3, -4, 5, 6])
    assert len(raw) == 36 and raw[:12] == bytes.fromhex("000000070000000900000000")
    rec = rdt.decode_record(raw)
    assert (rec.rdt_sequence, rec.ft_sequence, rec.status) == (7, 9, 0)
    np.testing.assert_allclose(rec.wrench(1e6, 1e3), [1.0, -2.5, 3e-6, -4e-3, 5e-3, 6e-3])
    for bad in (raw[:35], raw + b"\0", b""):
        with pytest.raises(rdt.RdtError):
            rdt.decode_record(bad)
    with pytest.raises(rdt.RdtError):
        rdt.decode_request(bytes.fromhex("4321000200000000"))
    assert rdt.wrench_to_counts([1e9, float("nan"), 0, 0, 0, 0], 1e6, 1e6)[:2] == [(1 << 31) - 1, 0]


def test_emulated_sensor_binds_to_loopback_only():
    with pytest.raises(ValueError, match="loopback"):
        NetFtServer("0.0.0.0", 0, period_ns=1_000_000)


@pytest.fixture
def sensor():
    server = NetFtServer("127.0.0.1", 0, counts_per_force=1e6, counts_per_torque=1e6, period_ns=1_000_000).start()
    yield server
    server.close()


def client_for(server, **kw):
    kw = {"dropout_timeout_s": 0.02, "fault_after_s": 0.3, "retry_initial_s": 0.02, "retry_max_s": 0.16, **kw}
    return rdt.NetFtClient("127.0.0.1", server.port, **kw).start()


def polled(client):
    """The client after it took what is queued (it reads its socket only when polled)."""
    client.poll()
    return client


def wait(predicate, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not predicate():
        time.sleep(0.002)
    return predicate()


def test_stream_gives_the_wrench(sensor):
    sensor.update([1.5, -2.0, 10.0, 0.1, -0.2, 0.3])
    with client_for(sensor) as client:
        assert wait(lambda: client.latest(0.01) is not None)
        np.testing.assert_allclose(client.latest().wrench, [1.5, -2.0, 10.0, 0.1, -0.2, 0.3], atol=1e-6)
        sensor.update([0, 0, 20.0, 0, 0, 0])
        assert wait(lambda: abs(client.latest().wrench[2] - 20.0) < 1e-6)
        assert client.stats["records"] > 1 and client.fault is None
        assert client.stats["invalid"] == 0                 # in order: see the test below


def test_records_leave_the_emulator_in_their_numbered_order(sensor):
    """update() (the emulator's thread) and the periodic repeat both send: a record numbered
    first and sent second used to reach the client out of order (~1 run in 20 of 0.3 s).
    Loopback delivers one socket's datagrams in send order, so the numbers must rise (UDP may drop
    some when this receiver falls behind the two senders: gaps are allowed, going back is not)."""
    import socket
    import threading

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.connect(("127.0.0.1", sensor.port))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.settimeout(0.2)
    rx.send(rdt.encode_request(rdt.CMD_START_REALTIME, 0))
    stop = threading.Event()

    def hammer():
        while not stop.is_set():
            sensor.update([0, 0, 1.0, 0, 0, 0])

    threads = [threading.Thread(target=hammer) for _ in range(2)]
    for t in threads:
        t.start()
    sequences = []
    deadline = time.monotonic() + 1.0
    try:
        while time.monotonic() < deadline:
            sequences.append(rdt.decode_record(rx.recv(64)).rdt_sequence)
    finally:
        stop.set()
        for t in threads:
            t.join()
        rx.close()
    assert len(sequences) > 1000
    back = [(a, b) for a, b in zip(sequences, sequences[1:]) if b <= a]
    assert not back, f"records arrived out of order: {back[:5]}"


def test_gaps_duplicates_and_reordering_are_counted():
    """The client's accounting on a stream a real network can give it (no socket involved)."""
    client = rdt.NetFtClient("127.0.0.1", 9, dropout_timeout_s=0.02)
    try:
        for seq in (1, 2, 5, 4, 5, 6):
            client.on_datagram(rdt.encode_record(seq, seq, 0, [seq, 0, 0, 0, 0, 0]))
        assert (client.stats["records"], client.stats["lost"], client.stats["invalid"]) == (6, 2, 2)
        assert client.latest().record.rdt_sequence == 6
    finally:
        client.sock.close()


def test_dropout_backoff_and_recovery(sensor):
    with client_for(sensor) as client:
        assert wait(lambda: client.latest(0.01) is not None)
        requests = sensor.requests
        sensor.pause(0.15)
        assert wait(lambda: polled(client).in_dropout, 0.5)
        assert client.latest(0.01) is None                  # no stale sample handed out
        assert wait(lambda: not polled(client).in_dropout, 1.0)       # the stream resumed
        assert client.stats["dropouts"] == 1 and client.fault is None
        # re-requests while silent: 0.02, 0.04, 0.08 s apart (exponential back-off)
        assert 2 <= sensor.requests - requests <= 5, sensor.requests - requests


def test_long_dropout_latches_a_fault_until_reset(sensor):
    with client_for(sensor) as client:
        assert wait(lambda: client.latest(0.01) is not None)
        sensor.pause(0.5)
        assert wait(lambda: polled(client).fault is not None, 1.0)
        assert "no RDT record" in client.fault
        assert not client.reset()[0]                          # still silent
        assert wait(lambda: client.latest(0.01) is not None, 1.5)
        assert client.fault is not None                       # latched after the stream is back
        assert client.reset()[0] and client.fault is None


def test_reconnect_when_the_sensor_starts_late():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    client = rdt.NetFtClient("127.0.0.1", port, dropout_timeout_s=0.02, fault_after_s=2.0,
                             retry_initial_s=0.02, retry_max_s=0.05).start()
    try:
        time.sleep(0.1)                                       # nobody there: requests refused/lost
        server = NetFtServer("127.0.0.1", port, period_ns=1_000_000).start()
        try:
            assert wait(lambda: client.latest(0.01) is not None, 1.0), client.stats
        finally:
            server.close()
    finally:
        client.close()


def test_status_error_and_garbage(sensor):
    with client_for(sensor) as client:
        assert wait(lambda: client.latest(0.01) is not None)
        sensor.send_garbage(3)
        assert wait(lambda: polled(client).stats["invalid"] >= 3)
        assert client.fault is None
        sensor.status = rdt.STATUS_ERROR | 0x10
        assert wait(lambda: polled(client).fault is not None)
        assert "status 0x80000010" in client.fault


def test_a_record_is_as_old_as_its_arrival_not_its_poll(sensor):
    """A record that waited in the socket (a stalled caller) is judged by when it came in."""
    with client_for(sensor, dropout_timeout_s=0.2, fault_after_s=1.0) as client:
        assert wait(lambda: sensor.clients)
        sensor.update([1.0, 0, 0, 0, 0, 0])
        came = time.monotonic()
        sensor.pause(10.0)                         # no repeat after it
        time.sleep(0.06)                           # no poll: the record waits in the socket
        polled_at = time.monotonic()
        assert client.latest(0.03) is None         # 60 ms old by its arrival, though the poll is new
        s = client.latest()
        assert s is not None and s.wrench[0] == pytest.approx(1.0)
        assert came - 0.01 <= s.received <= polled_at - 0.03


def test_a_backlog_left_unpolled_is_stale_data_not_a_dropout(sensor):
    """Nobody polls before the first step: the socket fills (and drops what comes later). Its
    newest record is then old, so no sample, but the stream is alive: no dropout, no fault."""
    with client_for(sensor, dropout_timeout_s=0.05, fault_after_s=0.2) as client:
        assert wait(lambda: sensor.clients)
        sensor.update([2.0, 0, 0, 0, 0, 0])      # the sensor repeats it every 2 ms from here on
        time.sleep(1.0)                          # > fault_after_s with no poll: ~500 records, the socket full
        sensor.pause(10.0)                       # so that no fresh record comes in while the poll drains
        client.poll()
        assert client.latest(0.01) is None       # the newest queued record is old (a full socket keeps the oldest)
        assert client.fault is None and not client.in_dropout and client.stats["dropouts"] == 0
        sensor.pause(0.0)
        assert wait(lambda: client.latest(0.01) is not None)     # fresh records follow


def test_drained_between_steps_a_step_decodes_only_the_records_since(sensor):
    """ft_sensor_driver drains its source every IDLE_S while no step comes: the first step of a
    run then decodes the records of one IDLE_S, not all those queued since configure (~3 ms of
    decoding at a 1 kHz free-run run's first step, which held its cycle)."""
    from avic_hw_bridge.ft_sources.netft import NetFtSource
    from avic_hw_bridge.nodes.ft_sensor_driver import IDLE_S

    with client_for(sensor, dropout_timeout_s=0.5, fault_after_s=5.0) as client:
        source = NetFtSource(client, {"max_sample_age_s": 0.01})
        assert wait(lambda: sensor.clients)
        sensor.update([3.0, 0, 0, 0, 0, 0])      # repeated every 2 ms from here on
        time.sleep(0.3)                          # undrained: ~150 records queue up
        before = client.stats["records"]
        assert source.sample(0)[0] == pytest.approx(3.0)
        assert client.stats["records"] - before > 50
        for _ in range(int(0.3 / IDLE_S)):       # as long again, drained as the node's idle timer does
            time.sleep(IDLE_S)
            source.drain()
        before = client.stats["records"]
        assert before > 100
        assert source.sample(1)[0] == pytest.approx(3.0)
        assert client.stats["records"] - before <= IDLE_S / 0.002 + 5
