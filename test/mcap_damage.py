"""Damage a real recording the way a bad disk or a bad copy does, for the readers' tests. The
chunk is located through mcap's own chunk indexes (the file's summary). with_strays adds the
messages of another publisher, as a recorder would have recorded them, and the /run_end of a
failed run."""
from __future__ import annotations

from pathlib import Path

from avic_ros.topics import CDR_STAMP, OPTIONAL_TOPICS, RUN_END, stamp_ns
from avic_sim.recording.metadata import RUN_END_METADATA, RUN_METADATA
from avic_sim.recording.reader import iter_raw_messages, read_metadata
from avic_sim.recording.writer import McapRunWriter


def chunk_indexes(path) -> list:
    """The file's ChunkIndex records, in file order."""
    from mcap.reader import SeekingReader

    with open(path, "rb") as f:
        return sorted(SeekingReader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _crc_at(index) -> int:
    # Chunk record: opcode (1), length, message start and end time, uncompressed size (8 each), CRC.
    return index.chunk_start_offset + 1 + 4 * 8


def corrupt_chunk(path, out, k: int):
    """Copy `path` to `out` with 8 bytes in the middle of chunk k's (compressed) records
    inverted. Returns chunk k's ChunkIndex."""
    index = chunk_indexes(path)[k]
    records_at = _crc_at(index) + 4 + 4 + len(index.compression) + 8  # CRC, compression, records length
    mid = records_at + index.compressed_size // 2
    data = bytearray(Path(path).read_bytes())
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    Path(out).write_bytes(bytes(data))
    return index


def set_chunk_crc(path, out, k: int, crc: int):
    """Copy `path` to `out` with chunk k's stored CRC set to `crc`. Returns its ChunkIndex."""
    index = chunk_indexes(path)[k]
    data = bytearray(Path(path).read_bytes())
    data[_crc_at(index):_crc_at(index) + 4] = crc.to_bytes(4, "little")
    Path(out).write_bytes(bytes(data))
    return index


def with_strays(path, out, strays=(), drop=(), run_end=None, end=None):
    """Copy recording `path` to `out` (its metadata, its messages in file order) with stray
    messages written in, as another publisher's would be recorded: strays, (after_ns, topic,
    stamp_ns, like_ns) each, a copy of the `topic` message stamped like_ns (its values) stamped
    stamp_ns, written after the messages logged at or before after_ns with log time after_ns.
    drop: (topic, stamp_ns) messages left out (a step lost). run_end: (after_ns, stamp_ns,
    cause), servo_bridge's /run_end of a failed run (level ERROR, `cause`, stamped stamp_ns),
    written as the strays are; end: the avic_run_end record instead of the file's. Returns
    `out`."""
    wanted, drop, drop_topics = {(topic, like) for _, topic, _, like in strays}, set(drop), {t for t, _ in drop}
    stamped = {}
    for _, channel, msg in iter_raw_messages(path, topics={t for t, _ in wanted}):
        if (channel.topic, stamp_ns(msg.data)) in wanted:
            stamped.setdefault((channel.topic, stamp_ns(msg.data)), msg.data)
    metadata = read_metadata(path)
    writer = McapRunWriter(out, flush_wall_s=None, metadata=metadata[RUN_METADATA])
    pending = sorted(list(strays) + ([(run_end[0], RUN_END, run_end[1], run_end[2])] if run_end else []),
                     key=lambda s: s[0])
    if run_end:
        writer.add_channel(RUN_END, OPTIONAL_TOPICS[RUN_END])

    def write_strays(before_ns):
        while pending and pending[0][0] < before_ns:
            after, topic, ns, like = pending.pop(0)
            if topic == RUN_END:
                writer.write_message(RUN_END, {
                    "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""},
                    "status": [{"level": 2, "name": "avic/servo_bridge", "message": like,
                                "hardware_id": "servo_bridge", "values": []}]}, after)
                continue
            data = bytearray(stamped[(topic, like)])
            CDR_STAMP.pack_into(data, 4, ns // 10**9, ns % 10**9)
            writer.write_serialized(topic, bytes(data), after)

    for schema, channel, msg in iter_raw_messages(path):
        write_strays(msg.log_time)
        writer.add_channel(channel.topic, schema.name)
        if channel.topic in drop_topics and (channel.topic, stamp_ns(msg.data)) in drop:
            continue
        writer.write_serialized(channel.topic, msg.data, msg.log_time, msg.publish_time)
    write_strays(float("inf"))
    writer.close(metadata.get(RUN_END_METADATA) if end is None else end)
    return Path(out)
