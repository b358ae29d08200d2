"""CiA 301 PDOs of an emulated device: when each PDO goes out or takes effect, and which SDO writes
to its parameters are refused (pure: no bus of its own, time passed in).

CiA 301 v4.2.0, 7.2.2 (PDO services) and 7.5.2.35-7.5.2.38 (objects 1400h-1BFFh):
- TPDO transmission type (1800h+n:02):
    0        acyclic synchronous: at a SYNC, if a mapped value changed since the last transmission
    1..240   cyclic synchronous: at every n-th SYNC
    254, 255 event-driven: when a mapped value changes, at most once per inhibit time
             (1800h+n:03, in 100 us), and whenever the event timer (1800h+n:05, in ms) runs out;
             once at the entry to OPERATIONAL
  An emulated drive samples its actual values at each SYNC (its cycle clock), so between two
  SYNCs only its statusword changes (a controlword, a fault).
- RPDO transmission type (1400h+n:02): 0..240 synchronous, the data take effect at the next
  SYNC; 254, 255 at once. A frame shorter than its mapping is not processed (EMCY 8210h).
- COB-ID (sub-index 1): bit 31 set, the PDO does not exist.
- The configuration is written in NMT PRE-OPERATIONAL only (else abort 08000022h, the present
  device state), in the standard sequence (the one canopen's PdoMap.save follows): invalidate the
  PDO, mapping sub-index 0 to 0, the entries, sub-index 0 to their number, validate. The abort
  codes otherwise are CANopenNode's (CO_PDO.c): a mapping entry written while the PDO exists
  or sub-index 0 is not 0 06010000h; an object that does not exist 06020000h, that cannot be
  mapped (a communication object, or the wrong access for the direction) 06040041h; more than 8
  entries or 64 bits 06040042h; a COB-ID changed while the PDO exists, a reserved transmission
  type (241..253, RTR only) or an inhibit time changed while the PDO exists 06090030h.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from canopen.sdo import SdoAbortedError

RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
PDO_NOT_VALID = 1 << 31
EVENT_TYPES = (254, 255)
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAPPING_LENGTH = 0x06040042
ABORT_VALUE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
EMCY_PDO_LENGTH = 0x8210


def _u(data: bytes) -> int:
    return int.from_bytes(bytes(data), "little")


@dataclass
class Pdo:
    """One PDO as configured when the device entered OPERATIONAL."""

    cob_id: int
    trans_type: int
    mapped: list[tuple[int, int, int]]      # (index, subindex, bytes)
    inhibit_s: float = 0.0                  # TPDO only
    event_timer_s: float = 0.0              # TPDO only
    syncs: int = 0                          # SYNCs counted towards a cyclic type
    last: bytes | None = None               # data last sent (TPDO)
    sent_t: float = -math.inf
    pending: bool = False                   # an event waits for its inhibit time / a type-0 SYNC
    waiting: bytes | None = None            # RPDO data held for the next SYNC
    pack: Callable[[object], bytes] | None = None
    """TPDO: the device's encoder of its data from a sample of the actual values, the same bytes
    as its mapped objects read one by one with that sample (set by the device; None: read them)."""
    length: int = field(init=False)         # bytes mapped

    def __post_init__(self) -> None:
        self.length = sum(n for _, _, n in self.mapped)


@dataclass
class PdoSet:
    """The PDOs of one emulated device; `read` gets an object's bytes (canopen LocalNode.get_data)."""

    count: int                                            # PDOs of each direction in the dictionary
    tpdos: list[Pdo] = field(default_factory=list)
    rpdos: dict[int, Pdo] = field(default_factory=dict)   # by COB-ID
    event_tpdos: list[Pdo] = field(default_factory=list)  # of tpdos, the event-driven ones
    cyclic_tpdos: list[Pdo] = field(default_factory=list)  # of tpdos, the cyclic synchronous ones (1..240)
    sync_rpdos: list[Pdo] = field(default_factory=list)   # of rpdos, the synchronous ones (0..240)

    # --- configuration (SDO) ------------------------------------------------------------
    def check_write(self, node, index: int, subindex: int, data: bytes, operational: bool) -> None:
        """Raise SdoAbortedError for a write CiA 301 refuses (module docstring); node: the
        canopen LocalNode whose object dictionary and stored values are meant."""
        base, n = index & 0xFE00, index & 0x01FF
        if base not in (RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP) or n >= self.count:
            return
        if operational:
            raise SdoAbortedError(ABORT_DEVICE_STATE)
        comm = (RPDO_COMM if base in (RPDO_COMM, RPDO_MAP) else TPDO_COMM) + n
        valid = not _u(node.get_data(comm, 1)) & PDO_NOT_VALID
        value = _u(data)
        if base in (RPDO_COMM, TPDO_COMM):
            if subindex == 1 and valid and not value & PDO_NOT_VALID and (value ^ _u(node.get_data(comm, 1))) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE)
            if subindex == 2 and 241 <= value <= 253:
                raise SdoAbortedError(ABORT_VALUE)
            if subindex == 3 and valid and base == TPDO_COMM:
                raise SdoAbortedError(ABORT_VALUE)
            return
        if valid or (subindex > 0 and _u(node.get_data(index, 0))):
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
        if subindex == 0:
            if value > 8 or sum(_u(node.get_data(index, s)) & 0xFF for s in range(1, value + 1)) > 64:
                raise SdoAbortedError(ABORT_MAPPING_LENGTH)
        elif value:
            self._check_mappable(node, value >> 16, value >> 8 & 0xFF, value & 0xFF, receive=base == RPDO_MAP)

    @staticmethod
    def _check_mappable(node, index: int, subindex: int, bits: int, receive: bool) -> None:
        od = node.object_dictionary
        if index not in od:
            raise SdoAbortedError(ABORT_NO_OBJECT)
        obj = od[index]
        if not hasattr(obj, "data_type"):
            if subindex not in obj:
                raise SdoAbortedError(ABORT_NO_OBJECT)
            obj = obj[subindex]
        if index < 0x2000 or len(obj) != bits or not (obj.writable if receive else obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    # --- NMT OPERATIONAL --------------------------------------------------------------------
    def start(self, read) -> list[int]:
        """Read the configuration (entering OPERATIONAL); returns the RPDO COB-IDs to listen to.
        The event-driven TPDOs go out once at the next events() call."""
        self.tpdos, self.rpdos = [], {}
        for n in range(self.count):
            for comm, mapping, receive in ((RPDO_COMM, RPDO_MAP, True), (TPDO_COMM, TPDO_MAP, False)):
                cob_id = _u(read(comm + n, 1))
                if cob_id & PDO_NOT_VALID:
                    continue
                entries = [_u(read(mapping + n, s)) for s in range(1, _u(read(mapping + n, 0)) + 1)]
                pdo = Pdo(cob_id & 0x7FF, _u(read(comm + n, 2)),
                          [(e >> 16, e >> 8 & 0xFF, (e & 0xFF) // 8) for e in entries])
                if receive:
                    self.rpdos[pdo.cob_id] = pdo
                else:
                    pdo.inhibit_s = _u(read(comm + n, 3)) * 100e-6
                    pdo.event_timer_s = _u(read(comm + n, 5)) * 1e-3
                    pdo.pending = pdo.trans_type in EVENT_TYPES
                    self.tpdos.append(pdo)
        self._sort()
        return list(self.rpdos)

    def _sort(self) -> None:
        self.event_tpdos = [pdo for pdo in self.tpdos if pdo.trans_type in EVENT_TYPES]
        self.cyclic_tpdos = [pdo for pdo in self.tpdos if pdo.trans_type and pdo.trans_type not in EVENT_TYPES]
        self.sync_rpdos = [pdo for pdo in self.rpdos.values() if pdo.trans_type <= 240]

    def stop(self) -> None:
        self.tpdos, self.rpdos = [], {}
        self._sort()

    # --- reception --------------------------------------------------------------------------
    def receive(self, cob_id: int, data: bytes) -> list[tuple[int, int, bytes]] | None:
        """An RPDO frame: the (index, subindex, bytes) to write now, [] if held for the next
        SYNC; None if it is shorter than its mapping (not processed: EMCY_PDO_LENGTH)."""
        pdo = self.rpdos[cob_id]
        if len(data) < pdo.length:
            return None
        if pdo.trans_type <= 240:
            pdo.waiting = bytes(data)
            return []
        return self._split(pdo, data)

    @staticmethod
    def _split(pdo: Pdo, data: bytes) -> list[tuple[int, int, bytes]]:
        out, at = [], 0
        for index, subindex, n in pdo.mapped:
            out.append((index, subindex, bytes(data[at:at + n])))
            at += n
        return out

    def synchronous_writes(self) -> list[tuple[int, int, bytes]]:
        """At a SYNC, first: the writes of the synchronous RPDOs received since the last one."""
        out = []
        for pdo in self.sync_rpdos:
            if pdo.waiting is not None:
                out += self._split(pdo, pdo.waiting)
                pdo.waiting = None
        return out

    # --- transmission -----------------------------------------------------------------------
    def _data(self, pdo: Pdo, read) -> bytes:
        return b"".join([read(index, subindex) for index, subindex, _ in pdo.mapped])

    def sync_frames(self, read, sample=None) -> list[tuple[Pdo, bytes]]:
        """The synchronous TPDOs (types 0..240) the next SYNC sends and their data, sampled with
        `read` now, or encoded from `sample` by a TPDO's `pack`; nothing changes (on_sync sends
        them)."""
        out = []
        for pdo in self.tpdos:
            kind = pdo.trans_type
            if kind in EVENT_TYPES or (kind and pdo.syncs + 1 < kind):
                continue
            if sample is not None and pdo.pack is not None:    # a cyclic one sampled only when sent
                data = pdo.pack(sample)
            else:
                data = self._data(pdo, read)
            if kind or data != pdo.last:
                out.append((pdo, data))
        return out

    def on_sync(self, now: float, read, send, frames: list[tuple[Pdo, bytes]] | None = None) -> None:
        """At a SYNC, after its writes and the sampling: the synchronous TPDOs (`frames`, from
        sync_frames before this SYNC with nothing changed since; None: sampled now), then the
        events the new sample raised."""
        for pdo, data in self.sync_frames(read) if frames is None else frames:
            self._send(pdo, data, now, send)
        for pdo in self.cyclic_tpdos:
            pdo.syncs = (pdo.syncs + 1) % pdo.trans_type
        self.events(now, read, send)

    def events(self, now: float, read, send) -> float | None:
        """The event-driven TPDOs due now (a changed value past its inhibit time, an event timer
        run out); returns the next instant one may fall due without a change (None: none)."""
        nxt = None
        for pdo in self.event_tpdos:
            data = self._data(pdo, read)
            if data != pdo.last:
                pdo.pending = True
            due = pdo.pending and now >= pdo.sent_t + pdo.inhibit_s
            if pdo.event_timer_s > 0 and now >= pdo.sent_t + pdo.event_timer_s:
                due = True
            if due:
                self._send(pdo, data, now, send)
            for t in ((pdo.sent_t + pdo.inhibit_s) if pdo.pending else None,
                      (pdo.sent_t + pdo.event_timer_s) if pdo.event_timer_s > 0 else None):
                if t is not None and (nxt is None or t < nxt):
                    nxt = t
        return nxt

    @staticmethod
    def _send(pdo: Pdo, data: bytes, now: float, send) -> None:
        send(pdo.cob_id, data)
        pdo.last, pdo.sent_t, pdo.pending = data, now, False
