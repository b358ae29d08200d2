"""CiA 301 PDO timing of the emulated drives (avic_hw_bridge.emulated.pdo), on a dictionary of
plain values: which TPDO goes out when (types 0, 1..240, 254/255 with inhibit time and event
timer), when RPDO data take effect (synchronous at the next SYNC, event-driven at once), and an
RPDO shorter than its mapping (not processed)."""
import struct

from avic_hw_bridge.emulated.pdo import PdoSet


def _dictionary(tpdo_type, inhibit_100us=0, event_ms=0, rpdo_type=255):
    """One RPDO (0x207: controlword + target) and one TPDO (0x187: statusword + position)."""
    return {
        (0x1400, 1): 0x207, (0x1400, 2): rpdo_type, (0x1600, 0): 2, (0x1600, 1): 0x60400010, (0x1600, 2): 0x607A0020,
        (0x1800, 1): 0x187, (0x1800, 2): tpdo_type, (0x1800, 3): inhibit_100us, (0x1800, 5): event_ms,
        (0x1A00, 0): 2, (0x1A00, 1): 0x60410010, (0x1A00, 2): 0x60640020,
        (0x6041, 0): 0x0237, (0x6064, 0): 0,
    }


class Drive:
    def __init__(self, **kw):
        self.values = _dictionary(**kw)
        self.sent = []          # (t, position)
        self.pdos = PdoSet(1)
        self.pdos.start(self.read)

    def read(self, index, subindex):
        size = {0x6041: 2, 0x1800: 4}.get(index, 4)
        value = self.values[(index, subindex)]
        return struct.pack("<H", value) if index == 0x6041 else value.to_bytes(size, "little", signed=index >= 0x6000)

    def send(self, cob_id, data):
        assert cob_id == 0x187
        self.sent.append((round(self.t, 4), struct.unpack("<Hi", data)[1]))

    def run(self, seconds, period_s=0.001, move=True):
        """SYNCs every period_s with the position moving one increment each (move), and the event
        timers looked at every 0.5 ms between them, as the emulator's supervisor does."""
        for k in range(round(seconds / 0.0005)):
            self.t = k * 0.0005
            if k % round(period_s / 0.0005) == 0:
                self.values[(0x6064, 0)] += move
                self.pdos.on_sync(self.t, self.read, self.send)
            else:
                self.pdos.events(self.t, self.read, self.send)


def test_cyclic_and_acyclic_synchronous_tpdos():
    every3 = Drive(tpdo_type=3)
    every3.run(0.012)
    assert [t for t, _ in every3.sent] == [0.002, 0.005, 0.008, 0.011]
    acyclic = Drive(tpdo_type=0)
    acyclic.run(0.004)
    acyclic.run(0.004, move=False)     # no change: nothing at the next SYNCs
    assert [p for _, p in acyclic.sent] == [1, 2, 3, 4]


def test_event_driven_tpdos_respect_the_inhibit_time_and_the_event_timer():
    each_change = Drive(tpdo_type=255)
    each_change.run(0.005)
    assert [p for _, p in each_change.sent] == [1, 2, 3, 4, 5]
    inhibited = Drive(tpdo_type=255, inhibit_100us=25)       # 2.5 ms between two transmissions
    inhibited.run(0.010)
    times = [t for t, _ in inhibited.sent]
    assert times == [0.0, 0.0025, 0.005, 0.0075] and [p for _, p in inhibited.sent] == [1, 3, 6, 8]
    timer = Drive(tpdo_type=254, event_ms=3)
    timer.run(0.010, move=False)                              # no change: the event timer alone
    assert [t for t, _ in timer.sent] == [0.0, 0.003, 0.006, 0.009]


def test_rpdos_take_effect_at_the_next_sync_or_at_once():
    frame = struct.pack("<Hi", 0x000F, 1234)
    sync = Drive(tpdo_type=1, rpdo_type=1)
    assert sync.pdos.receive(0x207, frame) == []
    assert sync.pdos.synchronous_writes() == [(0x6040, 0, frame[:2]), (0x607A, 0, frame[2:])]
    assert sync.pdos.synchronous_writes() == []               # taken once
    event = Drive(tpdo_type=1, rpdo_type=255)
    assert event.pdos.receive(0x207, frame) == [(0x6040, 0, frame[:2]), (0x607A, 0, frame[2:])]
    assert event.pdos.receive(0x207, frame[:5]) is None        # too short: not processed (EMCY 0x8210)


def test_the_tpdos_of_the_next_sync_sampled_ahead_change_nothing_until_it_sends_them():
    """emulated.epos4 samples a SYNC's answer ahead (sync_frames) and hands it to on_sync: the
    same transmissions as sampling at the SYNC, counters untouched in between."""
    ahead, now = Drive(tpdo_type=3), Drive(tpdo_type=3)
    for k in range(9):
        for d in (ahead, now):
            d.t = k * 0.001
            d.values[(0x6064, 0)] += 1
        due = ahead.pdos.sync_frames(ahead.read)
        assert ahead.pdos.sync_frames(ahead.read) == due        # asking twice changes nothing
        ahead.pdos.on_sync(ahead.t, ahead.read, ahead.send, due)
        now.pdos.on_sync(now.t, now.read, now.send)
    assert ahead.sent == now.sent == [(0.002, 3), (0.005, 6), (0.008, 9)]
