"""recover(): a truncated (e.g. after `kill -9`) or damaged recording rewritten into a
complete, indexed MCAP: everything up to a truncation, without the chunks that fail their CRC
(the valid chunks after one are kept). `avic recover` runs it."""
from __future__ import annotations

import os
import time
from pathlib import Path

from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from avic_sim.recording.reader import CorruptChunk, check_mcap_file, checked_records, is_complete, stream_errors
from avic_sim.recording.writer import DirectFile, default_compression


def recover(broken, fixed, overwrite: bool = False) -> dict:
    """Rewrite a recording (truncated, or with corrupt chunks) into a complete, indexed MCAP
    with the same header profile, schemas, channels (metadata included), metadata records,
    attachments and every message of every valid chunk: a chunk that fails its CRC is dropped
    and reading goes on after it; reading stops cleanly at a truncation.

    The output is written to a temporary file next to `fixed` and renamed onto it only once
    complete (os.replace): a failure leaves no file behind and an existing `fixed` untouched.
    An existing `fixed` is refused (FileExistsError) unless `overwrite`.
    Returns counts: messages, per-topic messages, schemas, channels, metadata, attachments,
    truncated, last log time, and dropped: chunks, messages (None if a dropped chunk has
    no message index; it includes messages whose channel was defined only in a dropped chunk),
    log_time_ns [first start, last end] and corrupt_chunks (each CorruptChunk as a dict).
    """
    broken, fixed = check_mcap_file(broken), Path(fixed)
    if fixed.exists() and broken.resolve() == fixed.resolve():
        raise ValueError("recover writes a new file: give a different output path")
    if fixed.exists() and not overwrite:
        raise FileExistsError(f"{fixed} exists")
    if fixed.is_dir() or not fixed.parent.is_dir():
        raise ValueError(f"{fixed}: not a file in an existing directory")
    tmp = fixed.with_name(f".{fixed.name}.{os.getpid()}-{time.monotonic_ns()}.tmp")
    try:
        counts = _recover_into(broken, tmp)
        os.replace(tmp, fixed)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return counts


def _recover_into(broken: Path, out_path: Path) -> dict:
    """recover()'s copy into a new file `out_path` (created exclusively, fsync'ed)."""
    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    # Definitions from the summary (a complete file) for channels whose records were in a dropped chunk.
    summary = None
    if is_complete(broken):
        with open(broken, "rb") as f:
            try:
                summary = SeekingReader(f).get_summary()
            except stream_errors():
                summary = None
    writer = None
    schema_ids, channel_ids, topics = {}, {}, {}
    counts = {"messages": 0, "topics": {}, "schemas": 0, "channels": 0, "metadata": 0, "attachments": 0,
              "truncated": True, "last_log_time_ns": None}
    corrupt: list[CorruptChunk] = []
    orphans = 0

    def add_schema(record) -> None:
        if record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            counts["schemas"] += 1

    def add_channel(record) -> None:
        if record.id not in channel_ids:
            if record.schema_id not in schema_ids and summary is not None and record.schema_id in summary.schemas:
                add_schema(summary.schemas[record.schema_id])
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), dict(record.metadata))
            topics[record.id] = record.topic
            counts["channels"] += 1

    out = DirectFile(out_path, exclusive=True)
    try:
        with open(broken, "rb", buffering=1 << 20) as f:
            records = checked_records(f)
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except stream_errors():
                    break  # the truncation
                if isinstance(record, Header):
                    writer = Writer(out, compression=kinds[default_compression()])
                    writer.start(profile=record.profile, library=record.library)
                elif writer is None:
                    raise ValueError(f"{broken}: no MCAP header")
                elif isinstance(record, CorruptChunk):
                    corrupt.append(record)
                elif isinstance(record, Schema):
                    add_schema(record)
                elif isinstance(record, Channel):
                    add_channel(record)
                elif isinstance(record, Message):
                    if record.channel_id not in channel_ids and summary is not None \
                            and record.channel_id in summary.channels:
                        add_channel(summary.channels[record.channel_id])
                    if record.channel_id not in channel_ids:
                        orphans += 1  # its channel was defined only in a dropped chunk
                        continue
                    writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    counts["messages"] += 1
                    topic = topics[record.channel_id]
                    counts["topics"][topic] = counts["topics"].get(topic, 0) + 1
                    last = counts["last_log_time_ns"]
                    counts["last_log_time_ns"] = record.log_time if last is None else max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                    counts["attachments"] += 1
                elif isinstance(record, (DataEnd, Footer)):
                    counts["truncated"] = False
                    break
        if writer is None:
            raise ValueError(f"{broken}: not an MCAP file (no header)")
        writer.finish()
        out.fsync()
    finally:
        out.close()
    known = [c.messages for c in corrupt]
    counts["dropped"] = {
        "chunks": len(corrupt),
        "messages": None if None in known else sum(known) + orphans,
        "log_time_ns": [min(c.start_ns for c in corrupt), max(c.end_ns for c in corrupt)] if corrupt else None,
        "corrupt_chunks": [c._asdict() for c in corrupt],
    }
    return counts
