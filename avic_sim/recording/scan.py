"""FastScan: the fast binary scanner under series_from_mcap (avic_sim.recording.series).

One streaming pass that takes each chunk's message index to gather the payloads of a topic
with numpy, and parses the CDR of these fixed-layout messages (constant frame_id and joint
names, avic_sim.recording.cdr_layout) as numpy structured arrays, decoding with mcap_ros2
only the messages that do not fit the layout. Each chunk's CRC is checked as by every reader
(avic_sim.recording.reader): the messages stop at the first corrupt chunk (FastScan.corrupt)."""
from __future__ import annotations

import struct
import zlib
from typing import Iterable

import lz4.frame
import numpy as np
import zstandard

from avic_sim.recording.cdr_layout import Layout, layout_clock, layout_float64, layout_joint_state, layout_stamped
from avic_sim.recording.reader import CorruptChunk, check_mcap_file, crc_mismatch
from avic_sim.recording.schemas import cdr_decoder


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x06, 0x07, 0x0C, 0x0F
_U64 = struct.Struct("<Q")
_U16 = struct.Struct("<H")          # a message record's channel id, right after its opcode and length
_PUBLISH_AT = 9 + 2 + 4 + 8         # a message record's publish time: after opcode, length, channel, sequence, log time


def _str_at(buf, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


def _map_at(buf, pos: int) -> tuple[dict, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    end, pos, out = pos + 4 + n, pos + 4, {}
    while pos < end:
        key, pos = _str_at(buf, pos)
        out[key], pos = _str_at(buf, pos)
    return out, end


def _stamp_part(part: dict) -> dict:
    """sec, nanosec -> stamp_ns (int64 ns)."""
    if "sec" in part:
        part["stamp_ns"] = part.pop("sec").astype(np.int64) * 1_000_000_000 + part.pop("nanosec").astype(np.int64)
    return part


# Per type: layout from a decoded sample, and the field values of a decoded message (the
# generic path for rows the layout does not fit).
def _vec(v, names="xyz"):
    return [getattr(v, c) for c in names]


def _msg_values(type_name: str, m) -> dict:
    if type_name == "geometry_msgs/msg/WrenchStamped":
        return {"w": _vec(m.wrench.force) + _vec(m.wrench.torque)}
    if type_name == "geometry_msgs/msg/Vector3Stamped":
        return {"v": _vec(m.vector)}
    if type_name == "geometry_msgs/msg/PoseStamped":
        return {"p": _vec(m.pose.position) + _vec(m.pose.orientation, "xyzw")}
    if type_name == "sensor_msgs/msg/JointState":
        return {"position": list(m.position), "velocity": list(m.velocity), "effort": list(m.effort)}
    if type_name == "std_msgs/msg/Float64":
        return {"data": m.data}
    if type_name == "diagnostic_msgs/msg/DiagnosticArray":   # /run_end: one status, its level
        return {"level": int(m.status[0].level) if m.status else -1}
    return {}


def _sample_layout(type_name: str, m) -> Layout | None:
    stamped = {"geometry_msgs/msg/WrenchStamped": "wrench", "geometry_msgs/msg/Vector3Stamped": "vector3",
               "geometry_msgs/msg/PoseStamped": "pose"}
    if type_name in stamped:
        return layout_stamped(stamped[type_name], m.header.frame_id)
    if type_name == "sensor_msgs/msg/JointState":
        return layout_joint_state(m.header.frame_id, list(m.name), len(m.position), len(m.velocity),
                                   len(m.effort))
    if type_name == "rosgraph_msgs/msg/Clock":
        return layout_clock()
    if type_name == "std_msgs/msg/Float64":
        return layout_float64()
    return None


def _stamp_of(type_name: str, m) -> tuple[int, int] | None:
    if type_name == "rosgraph_msgs/msg/Clock":
        return m.clock.sec, m.clock.nanosec
    header = getattr(m, "header", None)
    return (header.stamp.sec, header.stamp.nanosec) if header is not None else None


class _TopicColumns:
    """Payloads and receive times of one topic, parsed into column arrays (numpy structured views
    of the fixed layout; mcap_ros2 for the rows that do not fit it and for strings)."""

    BATCH_BYTES = 1 << 20

    def __init__(self, topic: str, type_name: str, schema_text: str):
        self.topic, self.type_name = topic, type_name
        self.decoder = cdr_decoder(type_name, schema_text)
        self.layout: Layout | None = None
        self.is_string = type_name == "std_msgs/msg/String"
        self._rows: list[np.ndarray] = []  # (n, L) uint8 blocks in the layout's size
        self._pending = 0
        self._log: list[np.ndarray] = []
        self._parts: list[dict] = []  # parsed batches: column -> array
        self._str_cache: dict[bytes, str] = {}  # std_msgs/String: a few distinct values
        self._str_values: list[str] = []
        self._str_log: list[int] = []

    def add_rows(self, rows: np.ndarray, received_ns: np.ndarray) -> None:
        if self.layout is None:
            self.add_blobs([r.tobytes() for r in rows], received_ns)
            return
        self._rows.append(rows)
        self._log.append(np.asarray(received_ns, dtype=np.int64))
        self._pending += rows.nbytes
        if self._pending >= self.BATCH_BYTES:  # blocks come per scan batch: parsed at once
            self._parse()

    def add_blobs(self, payloads: list, received_ns) -> None:
        if not payloads:
            return
        if self.is_string:
            cache, values = self._str_cache, self._str_values
            for p in payloads:
                p = bytes(p)
                value = cache.get(p)
                if value is None:
                    value = cache[p] = self.decoder(p).data
                values.append(value)
            self._str_log.extend(np.asarray(received_ns, dtype=np.int64).tolist())
            return
        if self.layout is None:
            self.layout = _sample_layout(self.type_name, self.decoder(bytes(payloads[0])))
        size = len(self.layout.template) if self.layout is not None else -1
        if self.layout is not None and all(len(p) == size for p in payloads):
            rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), size)
            self.add_rows(rows, received_ns)
            return
        self._parse()
        self._parts.append(self._generic(payloads, np.asarray(received_ns, dtype=np.int64)))

    def _generic(self, payloads: list, received_ns: np.ndarray) -> dict:
        """Decode with mcap_ros2 (rows that do not fit the fixed layout, and strings)."""
        cols: dict[str, list] = {"received_ns": list(received_ns), "sec": [], "nanosec": []}
        for p in payloads:
            m = self.decoder(bytes(p))
            stamp = _stamp_of(self.type_name, m)
            if stamp is not None:
                cols["sec"].append(stamp[0])
                cols["nanosec"].append(stamp[1])
            for key, value in _msg_values(self.type_name, m).items():
                cols.setdefault(key, []).append(value)
        out = {k: np.asarray(v) for k, v in cols.items() if len(v)}
        return _stamp_part(out)

    def _parse(self) -> None:
        if not self._rows:
            return
        rows = np.concatenate(self._rows) if len(self._rows) > 1 else self._rows[0]
        received_ns = np.concatenate(self._log) if len(self._log) > 1 else self._log[0]
        self._rows, self._log, self._pending = [], [], 0
        rec, ok = self.layout.decode(rows)
        part = {"received_ns": received_ns}
        for name in rec.dtype.names:
            part[name] = np.array(rec[name])
        part = _stamp_part(part)
        if not ok.all():  # e.g. another frame_id: decode those rows one by one
            bad = np.flatnonzero(~ok)
            fixed = self._generic([rows[i].tobytes() for i in bad], received_ns[bad])
            for name in part:
                if name in fixed:
                    part[name][bad] = fixed[name]
        self._parts.append(part)

    def _strings(self) -> dict:
        out = {"received_ns": np.array(self._str_log, dtype=np.int64), "data": np.array(self._str_values, dtype=object)}
        self._str_values, self._str_log = [], []
        return out

    def columns(self) -> dict:
        if self.is_string:
            return self._strings()
        self._parse()
        parts = [p for p in self._parts if len(p["received_ns"])]
        if not parts:
            return {"received_ns": np.zeros(0, dtype=np.int64)}
        self._parts = []  # consumed: the columns replace the parts
        keys = [k for k in parts[0] if all(k in p for p in parts)]
        out = {}
        for k in keys:
            out[k] = np.concatenate([p.pop(k) for p in parts]) if len(parts) > 1 else parts[0].pop(k)
        return out


class _BadChunk(ValueError):
    """A chunk whose records do not decompress or do not match their CRC (the reason)."""


class FastScan:
    """One streaming pass over an MCAP file collecting the payloads of some topics.

    Chunks are decompressed one by one and processed in batches of ~8 MB: the message index
    after each chunk gives every message's offset, so a topic's payloads (constant length in a
    fixed-layout topic) are gathered with one numpy row take per batch. The bytes an index
    does not cover (schema and channel records, unindexed messages of a truncated tail, a
    chunk without index) are walked record by record; the messages found there join the same
    gather. A truncated last record ends the pass: a chunk cut short is lost. Each chunk's
    CRC is checked (0: not computed, accepted); at the first corrupt chunk (`corrupt`) the
    messages stop: that chunk and every later one are left unopened, the metadata records
    after them are still read."""

    BATCH_BYTES = 8 << 20

    def __init__(self, topics: Iterable[str]):
        self.wanted = set(topics)
        self.schemas: dict[int, tuple[str, str]] = {}
        self.channels: dict[int, tuple[str, int]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.columns: dict[int, _TopicColumns] = {}
        self.counts: dict[str, int] = {}
        self.truncated = True
        self.corrupt: CorruptChunk | None = None
        self.chunks = 0
        self._first_ns: int | None = None
        self._batch: list[tuple[bytes, list[bytes]]] = []
        self._batch_bytes = 0

    def _column(self, cid: int) -> _TopicColumns | None:
        col = self.columns.get(cid)
        if col is None:
            ch = self.channels.get(cid)
            if ch is None or ch[0] not in self.wanted or ch[1] not in self.schemas:
                return None
            name, text = self.schemas[ch[1]]
            col = self.columns[cid] = _TopicColumns(ch[0], name, text)
        return col

    def _record(self, op: int, buf, pos: int, end: int) -> None:
        if op == _OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", buf, pos)
            name, p = _str_at(buf, pos + 2)
            _encoding, p = _str_at(buf, p)
            (n,) = struct.unpack_from("<I", buf, p)
            self.schemas[sid] = (name, bytes(buf[p + 4:p + 4 + n]).decode())
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", buf, pos)
            topic, _ = _str_at(buf, pos + 4)
            self.channels[cid] = (topic, sid)
        elif op == _OP_METADATA:
            name, p = _str_at(buf, pos)
            self.metadata[name], _ = _map_at(buf, p)

    def _walk(self, buf, start: int, stop: int, found: list) -> None:
        """Records in buf[start:stop] one by one; messages go to `found` as (channel, offset)."""
        pos = start
        while pos + 9 <= stop:
            op = buf[pos]
            (length,) = _U64.unpack_from(buf, pos + 1)
            end = pos + 9 + length
            if end > stop:
                break
            if op == _OP_MESSAGE:
                (cid,) = _U16.unpack_from(buf, pos + 9)
                found.append((cid, pos))
            else:
                self._record(op, buf, pos + 9, end)
            pos = end

    @staticmethod
    def _decompress(body: bytes) -> bytes:
        """The chunk's records, CRC-checked; _BadChunk(reason) if they do not decompress to
        their size and CRC."""
        _start, _end, size, crc = struct.unpack_from("<QQQI", body, 0)
        compression, p = _str_at(body, 28)
        if compression not in ("", "zstd", "lz4"):
            raise ValueError(f"unsupported chunk compression {compression!r}")
        (n,) = _U64.unpack_from(body, p)
        data = memoryview(body)[p + 8:p + 8 + n]
        if len(data) < n:
            raise _BadChunk(f"its records are {n} bytes long, the chunk holds {len(data)}")
        try:
            if compression == "zstd":
                data = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
            elif compression == "lz4":
                data = lz4.frame.decompress(data)
            else:
                data = bytes(data)
        except Exception as exc:  # noqa: BLE001 - whatever the codec raises on bad bytes
            raise _BadChunk(f"its records do not decompress ({type(exc).__name__}: {exc})") from None
        if len(data) != size:
            raise _BadChunk(f"its records decompress to {len(data)} bytes, not {size}")
        if crc and zlib.crc32(data) != crc:
            raise _BadChunk(crc_mismatch(crc, zlib.crc32(data)))
        return data

    def _add_chunk(self, body: bytes, indexes: list[bytes], offset: int) -> None:
        start, end = struct.unpack_from("<QQ", body, 0)
        self._first_ns = start if self._first_ns is None else self._first_ns
        try:
            data = self._decompress(body)
        except _BadChunk as exc:
            messages = sum(struct.unpack_from("<HI", rec, 0)[1] // 16 for rec in indexes) if indexes else None
            self.corrupt = CorruptChunk(offset, start, end, self._first_ns, messages, str(exc))
            return
        self.chunks += 1
        self._batch.append((data, indexes))
        self._batch_bytes += len(data)
        if self._batch_bytes >= self.BATCH_BYTES:
            self._process()

    def _process(self) -> None:
        """Gather the batch's messages of the wanted topics."""
        if not self._batch:
            return
        batch, self._batch, self._batch_bytes = self._batch, [], 0
        datas = [d for d, _ in batch]
        data = b"".join(datas) if len(datas) > 1 else datas[0]
        sizes = np.array([len(d) for d in datas], dtype=np.int64)
        bases = np.r_[0, np.cumsum(sizes)]
        arr = np.frombuffer(data, dtype=np.uint8)
        views: dict[int, np.ndarray] = {}

        def rows_at(offs: np.ndarray, size: int) -> np.ndarray:
            """(len(offs), size) copy of the bytes at each offset: a row take on a strided view."""
            view = views.get(size)
            if view is None:
                view = views[size] = np.ndarray((max(len(data) - size + 1, 0), size), np.uint8, data, 0, (1, 1))
            return view[offs]

        def record_ends(offs: np.ndarray) -> np.ndarray:
            return offs + 9 + rows_at(offs + 1, 8).view("<u8").ravel().astype(np.int64)

        # Index entries per channel, offsets made global; chunk number of each entry.
        per_channel: dict[int, list] = {}
        chunk_ids, chunk_lens, all_offs = [], [], []
        for k, (_, indexes) in enumerate(batch):
            for rec in indexes:
                cid, nbytes = struct.unpack_from("<HI", rec, 0)
                e = np.frombuffer(rec, dtype="<u8", count=nbytes // 8, offset=6).reshape(-1, 2).astype(np.int64)
                e[:, 1] += bases[k]
                per_channel.setdefault(cid, []).append(e[:, 1])   # offsets (the index's log times unused)
                all_offs.append(e[:, 1])
                chunk_ids.append(k)
                chunk_lens.append(len(e))
        offs = np.concatenate(all_offs) if all_offs else np.zeros(0, np.int64)
        chunk_of = np.repeat(np.array(chunk_ids, dtype=np.int64), chunk_lens)
        # A chunk is covered when its indexed records tile it exactly: starts unique and in
        # range, each end the next start or the chunk's end, sizes summing to the chunk size.
        tiled = np.zeros(len(batch), dtype=bool)
        if len(offs):
            in_range = (offs >= bases[chunk_of]) & (offs + 9 <= bases[chunk_of + 1])
            if in_range.all():
                ends = record_ends(offs)
                starts = np.zeros(len(data) + 1, dtype=bool)
                starts[offs] = True
                starts[bases[-1]] = True
                hi = bases[chunk_of + 1]
                ok_end = (ends <= hi) & (starts[np.minimum(ends, len(data))] | (ends == hi))
                covered = np.bincount(chunk_of, weights=ends - offs, minlength=len(batch))
                bad = np.bincount(chunk_of, weights=(~ok_end).astype(float), minlength=len(batch))
                unique = np.count_nonzero(starts[:-1]) == len(offs)
                tiled = (covered == sizes) & (bad == 0) & starts[bases[:-1]] & bool(unique) \
                    & bool(np.all(arr[offs] == _OP_MESSAGE))
                tiled &= np.bincount(chunk_of, minlength=len(batch)) > 0
        # Chunks not tiled by their index: walk the bytes the (valid part of the) index leaves.
        found: list = []
        drop = np.zeros(len(batch), dtype=bool)
        for k in np.flatnonzero(~tiled).tolist():
            o = np.sort(offs[chunk_of == k])
            lo, hi = bases[k], bases[k + 1]
            if len(o):
                e = record_ends(o) if (o[0] >= lo and o[-1] + 9 <= hi) else None
                if e is None or not (np.all(arr[o] == _OP_MESSAGE) and np.all(e <= hi) and np.all(e[:-1] <= o[1:])):
                    drop[k] = True  # an index that does not describe its chunk: walk it all
                    o = o[:0]
            if len(o):
                starts, stops = np.r_[lo, e], np.r_[o, hi]
            else:
                starts, stops = np.array([lo]), np.array([hi])
            for a, b in zip(starts.tolist(), stops.tolist()):
                if b > a:
                    self._walk(data, a, b, found)
        if drop.any():
            for cid in list(per_channel):
                per_channel[cid] = [e for e in per_channel[cid] if not drop[np.searchsorted(bases, e[0], "right") - 1]]
        if found:
            f = np.array(found, dtype=np.int64).reshape(-1, 2)
            for cid in np.unique(f[:, 0]).tolist():
                per_channel.setdefault(cid, []).append(f[f[:, 0] == cid, 1])
        for cid, parts in per_channel.items():
            if not parts:
                continue
            o = np.concatenate(parts) if len(parts) > 1 else parts[0]
            if len(o) > 1 and not np.all(o[1:] > o[:-1]):  # file order
                o = np.sort(o, kind="stable")
            t = rows_at(o + _PUBLISH_AT, 8).view("<u8").ravel().astype(np.int64)   # receive times (run_clock)
            topic = self.channels.get(cid, ("?",))[0]
            self.counts[topic] = self.counts.get(topic, 0) + len(o)
            col = self._column(cid)
            if col is None:
                continue
            plen = rows_at(o + 1, 8).view("<u8").ravel().astype(np.int64) - 22
            if col.layout is None and not col.is_string:
                col.add_blobs([data[o[0] + 31:o[0] + 31 + plen[0]]], t[:1])
                o, t, plen = o[1:], t[1:], plen[1:]
                if not len(o):
                    continue
            size = len(col.layout.template) if col.layout is not None else -1
            if col.layout is not None and np.all(plen == size):
                col.add_rows(rows_at(o + 31, size), t)
            else:
                col.add_blobs([data[a + 31:a + 31 + n] for a, n in zip(o.tolist(), plen.tolist())], t)

    def scan(self, path) -> "FastScan":
        with open(check_mcap_file(path), "rb", buffering=1 << 20) as f:
            f.seek(8)
            pending: tuple[bytes, list, int] | None = None
            while True:
                offset = f.tell()
                head = f.read(9)
                if len(head) < 9:
                    break
                op = head[0]
                (length,) = _U64.unpack_from(head, 1)
                body = f.read(length)
                if len(body) < length:
                    break
                if op == _OP_MESSAGE_INDEX and pending is not None:
                    pending[1].append(body)
                    continue
                if pending is not None:
                    self._add_chunk(*pending)
                    pending = None
                if op == _OP_CHUNK:
                    if self.corrupt is None:
                        pending = (body, [], offset)
                elif op in (_OP_DATA_END, _OP_FOOTER):
                    self.truncated = False
                    break
                elif op == _OP_MESSAGE and self.corrupt is not None:
                    continue
                elif op == _OP_MESSAGE:  # an unchunked file
                    self._process()
                    self._batch.append((head + body, []))
                    self._process()
                else:
                    self._record(op, body, 0, length)
            if pending is not None:  # the file ends after this chunk: its index may be cut short
                self._add_chunk(pending[0], [], pending[2])
            self._process()
        return self
