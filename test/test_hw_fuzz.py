"""100,000 seeded random frames into every decoder and receive path: nothing may raise."""
import random

import can
import numpy as np
from canopen.profiles.p402 import State402

from avic_hw_bridge.bridge import Bridge, BridgeConfig
from avic_hw_bridge.drives import myrio as mp
from avic_hw_bridge.drives.base import DriveFeedback
from avic_hw_bridge.drives.epos4 import decode_state
from avic_hw_bridge.ft_sources import netft as rdt
from avic_hw_bridge.units import JointLimits, JointScaling

N = 100_000


def frames(rng, ids):
    for _ in range(N):
        can_id = rng.choice(ids) if rng.random() < 0.8 else rng.randrange(0x800)
        data = bytes(rng.getrandbits(8) for _ in range(rng.choice((0, 1, 3, 5, 7, 8, 8, 8))))
        yield can_id, data


def test_fuzz_myrio_master_receive_and_decoders():
    rng = random.Random(20240611)
    n = 3
    master = mp.MyRioBus(can.Bus(interface="virtual", channel="fuzz"), [JointScaling()] * n,
                         [JointLimits(-2.8, 2.8, 3.0)] * n, 1_000_000)
    ids = [mp.DEFAULT_BASE + k + j for k in (mp.SETPOINT, mp.FEEDBACK, mp.TELEMETRY) for j in range(n)]
    accepted = 0
    try:
        for i, (can_id, data) in enumerate(frames(rng, ids)):
            if i % 100 == 0:
                master.seq = rng.randrange(256)
            master.on_message(can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                                          is_error_frame=rng.random() < 0.001))
            for decode in (mp.decode_setpoint, mp.decode_feedback, mp.decode_telemetry):
                try:
                    decode(can_id, data, n_joints=n)
                    accepted += 1
                except mp.FrameError:
                    pass
        for fb in master.feedback(0.0):
            assert np.isfinite(fb.position)
    finally:
        master.bus.shutdown()
    assert sum(master.rejected.values()) > N // 2
    assert accepted < N * 0.01          # random bytes almost never pass the CRC


def test_fuzz_rdt_client_and_statusword_and_bridge():
    rng = random.Random(7)
    client = rdt.NetFtClient("127.0.0.1", 9, dropout_timeout_s=10.0, fault_after_s=10.0)
    bridge = Bridge(BridgeConfig([JointLimits(-2.8, 2.8, 3.0)] * 2, 1_000_000))
    bridge.start(0.0)
    states = ("enabled", "quick_stop", "fault", "disabled", "unknown")
    try:
        for k in range(N // 4):
            size = rng.choice((rdt.RECORD_SIZE, rdt.RECORD_SIZE, 0, 12, 35, 37, 64))
            client.on_datagram(bytes(rng.getrandbits(8) for _ in range(size)))
            assert decode_state(rng.getrandbits(16)) in ("UNKNOWN", *State402.SW_MASK)
            value = rng.choice((rng.uniform(-10, 10), float("nan"), float("inf"), 1e300))
            bridge.set_command([value, rng.uniform(-3, 3)], rng.choice((None, [], [value, 0.0], [1.0])), k * 1e-3)
            fb = [DriveFeedback(rng.choice((rng.uniform(-3, 3), float("nan"))), 0.0, 0.0, rng.choice(states),
                                rng.random() < 0.9, rng.random() < 0.99) for _ in range(2)]
            out = bridge.step(k * 1e-3, fb)
            assert all(np.isfinite(out.targets)) and all(-2.8 <= t <= 2.8 for t in out.targets
                                                           if bridge.state == "RUNNING")
            if bridge.state == "FAULT" and rng.random() < 0.05:
                bridge.reset(k * 1e-3)
    finally:
        client.sock.close()
    assert client.stats["invalid"] > 0


def test_fuzz_epos4_master_receive_path():
    """Random frames on the ids a configured EPOS4 master listens to (TPDOs, EMCY, heartbeat)."""
    from avic_hw_bridge.rig import EmulatedRig

    rng = random.Random(99)
    with EmulatedRig("epos4", start=False) as rig:
        net = rig.hw.bus.network
        ids = [base + node for base in (0x180, 0x280, 0x80, 0x700) for node in (1, 2, 3)]
        for can_id, data in frames(rng, ids):
            if can_id in (0, 0x80) or 0x580 <= can_id < 0x600 or 0x600 <= can_id < 0x680:
                continue   # NMT/SYNC/SDO: not the master's receive path
            net.notify(can_id, bytearray(data), 0.0)
        fb = rig.hw.bus.feedback(0.0)
        assert len(fb) == 3 and all(np.isfinite(f.position) for f in fb)
        assert rig.hw.bus.counters.rx_invalid > N // 4
