"""Reading a recording record by record: the file checks (check_mcap_file, is_complete), the
CRC-checked record stream (checked_records), the raw and decoded messages (iter_raw_messages,
iter_messages) and the metadata records (read_metadata).

Every reader checks each chunk's CRC (0: not computed, accepted): the readers stop at a
corrupt chunk and name it (CorruptChunk, raised as CorruptChunkError); avic_sim.recording.recover
drops it and keeps the valid chunks after it. A truncated file (its writer was killed) is
read up to its last complete chunk, with a TruncatedRecordingWarning. Memory: one chunk.
For analysis, avic_sim.recording.series is the fast path."""
from __future__ import annotations

import struct
import warnings
import zlib
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import zstandard
from mcap.exceptions import EndOfFile, McapError, UnsupportedCompressionError
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory


class RecordedMessage(NamedTuple):
    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    message: Any


class TruncatedRecordingWarning(UserWarning):
    """The recording ends without a summary (e.g. its writer was killed)."""


class CorruptChunk(NamedTuple):
    """A chunk whose records do not match their CRC, or do not decompress or parse: none of
    its records is used. A CRC of 0 means "not computed" (MCAP spec) and is accepted."""

    offset: int             # of the chunk record, bytes from the start of the file
    start_ns: int           # the chunk's message_start_time and message_end_time (log time)
    end_ns: int
    first_ns: int           # message_start_time of the file's first chunk: times are shown from it
    messages: int | None    # in its message index (None: no index follows it)
    reason: str

    def __str__(self) -> str:
        count = "" if self.messages is None else f", {self.messages} messages"
        return (f"corrupt chunk at byte {self.offset} (log time {(self.start_ns - self.first_ns) / 1e9:.3f}-"
                f"{(self.end_ns - self.first_ns) / 1e9:.3f} s from the first message{count}): {self.reason}")


class CorruptChunkError(ValueError):
    """A read stopped at a corrupt chunk (`chunk`: the CorruptChunk)."""

    def __init__(self, path, chunk: CorruptChunk):
        super().__init__(f"{path}: {chunk}")
        self.chunk = chunk


def crc_mismatch(stored: int, computed: int) -> str:
    """The reason a CorruptChunk gives for a CRC that does not match."""
    return f"CRC mismatch (stored {stored:#010x}, computed {computed:#010x})"


_MAGIC = b"\x89MCAP0\r\n"


def check_mcap_file(path) -> Path:
    """`path` as a Path if it names a file that starts with the MCAP magic; else a ValueError
    saying what it is (missing, a directory, unreadable, not MCAP)."""
    path = Path(path)
    if path.is_dir():
        hint = f" (the run's recording is {path / 'run.mcap'})" if (path / "run.mcap").is_file() else ""
        raise ValueError(f"{path} is a directory, not an MCAP file{hint}")
    try:
        with open(path, "rb") as f:
            magic = f.read(8)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror})") from None
    if magic != _MAGIC:
        raise ValueError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    return path


def is_complete(path) -> bool:
    """True if the file ends with a footer and the MCAP magic (it was closed)."""
    path = Path(path)
    size = path.stat().st_size
    if size < 8 + 9 + 20 + 8:
        return False
    with open(path, "rb") as f:
        f.seek(size - 8 - 29)
        tail = f.read()
    return tail[-8:] == _MAGIC and tail[0] == 0x02


def stream_errors() -> tuple:
    """The exceptions mcap's readers (and the codecs under them) raise on a truncated or
    damaged file: what a reader catches to stop at the last complete record."""
    errors = [McapError, EOFError, struct.error, ValueError, zlib.error, UnicodeDecodeError, KeyError]
    try:
        errors.append(zstandard.ZstdError)
    except ImportError:
        pass
    try:
        errors.append(EndOfFile)
    except ImportError:
        pass
    return tuple(errors)


def checked_records(f) -> Iterator:
    """Every record of an open MCAP file in file order: mcap's StreamReader for the top-level
    records, each chunk opened by mcap's breakup_chunk with its CRC checked. A chunk that
    fails is yielded as one CorruptChunk in place of its records, after its message index
    (which gives its message count). A truncated file ends in the reader's error, as with
    mcap's own readers (a record cut short never reaches the CRC check)."""
    records = StreamReader(f, emit_chunks=True).records
    first_ns, bad = None, None
    while True:
        offset = f.tell()  # the reader reads no further than the record it yields
        try:
            record = next(records, None)
        except Exception:
            if bad is not None:
                yield bad
            raise
        if bad is not None:
            if isinstance(record, MessageIndex):
                bad = bad._replace(messages=(bad.messages or 0) + len(record.records))
                continue
            yield bad
            bad = None
        if record is None:
            return
        if not isinstance(record, Chunk):
            yield record
            continue
        first_ns = record.message_start_time if first_ns is None else first_ns
        try:
            inner = breakup_chunk(record, validate_crc=True)
        except UnsupportedCompressionError:
            raise
        except Exception as exc:  # noqa: BLE001 - whatever the codec or parser raises on bad bytes
            reason = (crc_mismatch(exc.expected, exc.actual) if isinstance(exc, CRCValidationError)
                      else f"its records do not decompress or parse ({type(exc).__name__}: {exc})")
            bad = CorruptChunk(offset, record.message_start_time, record.message_end_time, first_ns, None, reason)
            continue
        yield from inner


def iter_raw_messages(path, topics: Iterable[str] | None = None, what: str = "read") -> Iterator[tuple]:
    """(schema, channel, message) of the recorded messages of `topics` (None: all) in file
    order, raw, as mcap's NonSeekingReader gives them but with every chunk CRC-checked
    (checked_records): a corrupt chunk raises CorruptChunkError. Memory: one chunk. A file
    without a summary (its writer was killed) ends at its last complete chunk with a
    TruncatedRecordingWarning ('{what} up to ...'); in a complete file the error is raised."""
    path = check_mcap_file(path)
    wanted = None if topics is None else set(topics)
    complete = is_complete(path)
    schemas, channels = {}, {}
    with open(path, "rb", buffering=1 << 20) as f:
        records = checked_records(f)
        while True:
            try:
                record = next(records, None)
            except stream_errors() as exc:
                if complete:
                    raise
                warnings.warn(f"{path}: truncated recording, {what} up to the last complete chunk "
                              f"({type(exc).__name__})", TruncatedRecordingWarning, stacklevel=3)
                return
            if record is None:
                return
            if isinstance(record, Message):
                channel = channels[record.channel_id]
                if wanted is None or channel.topic in wanted:
                    yield schemas.get(channel.schema_id), channel, record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, CorruptChunk):
                raise CorruptChunkError(path, record)


def iter_messages(path, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """Stream the decoded messages of a recording in file order (mcap_ros2 decoder), through
    iter_raw_messages: chunk by chunk, CRC-checked (a corrupt chunk raises CorruptChunkError),
    a truncated file up to its last complete chunk with a TruncatedRecordingWarning. (mcap's
    SeekingReader, in file order, decompresses every chunk before it yields the first
    message.) ~20-50k messages/s: for analysis use series_from_mcap.
    """
    factory, decoders = DecoderFactory(), {}
    for schema, channel, msg in iter_raw_messages(path, topics):
        decode = decoders.get(channel.id)
        if decode is None:
            decode = decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
            if decode is None:
                raise ValueError(f"{path}: no decoder for {channel.topic} ({channel.message_encoding})")
        yield RecordedMessage(channel.topic, schema.name if schema else "", msg.log_time,
                              msg.publish_time, msg.sequence, decode(msg.data))


def read_metadata(path) -> dict[str, dict[str, str]]:
    """{name: {key: value}} of every metadata record (also of a truncated file, and past a
    corrupt chunk: metadata records are outside the chunks, which are not opened)."""
    out = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Metadata):
                    out[record.name] = dict(record.metadata)
        except stream_errors():
            pass
    return out
