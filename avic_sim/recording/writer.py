"""McapRunWriter: one run into one MCAP file (profile ros2: `ros2msg` schemas, `cdr`
messages, `offered_qos_profiles` channel metadata, the `avic_run` metadata record), used by
the batch simulator (avic_sim.recording.batch) and the ROS recorder node.

Crash safety: a chunk is closed and written to the OS as soon as it spans `flush_period_ns`
of log time (100 ms), `flush_wall_s` of wall time (100 ms) or `chunk_size` bytes, and the
file object is unbuffered (DirectFile), so a `kill -9` loses only the open chunk: at most
~100 ms of messages. avic_sim.recording.recover turns such a truncated file into a complete,
indexed one."""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from avic_sim.recording.metadata import RUN_END_METADATA, RUN_METADATA, package_version
from avic_sim.recording.schemas import cdr_encoder, message_definition, qos_yaml


FLUSH_PERIOD_NS = 100_000_000
FLUSH_WALL_S = 0.1
CHUNK_SIZE = 256 * 1024


def default_compression() -> str:
    """zstd, else lz4, else none: the first codec installed."""
    for name, module in (("zstd", "zstandard"), ("lz4", "lz4")):
        if importlib.util.find_spec(module) is not None:
            return name
    return "none"


class DirectFile:
    """Unbuffered binary file for mcap's Writer: every write reaches the OS at once, so a
    killed process leaves all completed records on disk (mcap wraps a RawIOBase in a
    BufferedWriter, which would hold back up to 8 KiB)."""

    def __init__(self, path: Path, exclusive: bool = False, fd: int | None = None):
        self._file = open(path if fd is None else fd, "xb" if exclusive else "wb", buffering=0)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        size = view.nbytes
        while view.nbytes:
            view = view[self._file.write(view):]
        self._pos += size
        return size

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


@dataclasses.dataclass
class _Channel:
    id: int
    topic: str
    type_name: str
    schema_id: int
    sequence: int = 0
    count: int = 0
    encoder: Any = None


class McapRunWriter:
    """MCAP writer for one run (profile ros2), crash-safe to ~100 ms of data.

    Flush policy: the open chunk is closed, compressed and written to the (unbuffered) file as
    soon as it spans `flush_period_ns` of log time, or `flush_wall_s` s of wall time passed
    since the last flush (None: off), or it holds `chunk_size` bytes. A `kill -9` thus loses
    the open chunk only. Call `flush_if_due()` from a timer when messages may stop arriving,
    and `close()` at the end (summary and indexes). Thread-safe.
    """

    def __init__(self, path, chunk_size: int = CHUNK_SIZE, compression: str | None = None,
                 flush_period_ns: int | None = FLUSH_PERIOD_NS, flush_wall_s: float | None = FLUSH_WALL_S,
                 metadata: dict[str, str] | None = None, fd: int | None = None):
        """fd: a file descriptor open on `path` to write to (the file is opened otherwise)."""
        compression = default_compression() if compression is None else compression
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                 "": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.path = Path(path)
        self.compression = compression or "none"
        self.chunk_size = int(chunk_size)
        self.flush_period_ns = flush_period_ns
        self.flush_wall_s = flush_wall_s
        self._file = DirectFile(self.path, fd=fd)
        # mcap's own size limit only as a backstop: this class decides when a chunk closes
        self._writer = Writer(self._file, chunk_size=2 * self.chunk_size, compression=kinds[compression])
        self._writer.start(profile="ros2", library=f"{LIBRARY_IDENTIFIER} avic/{package_version()}")
        self._lock = threading.Lock()
        self._channels: dict[str, _Channel] = {}
        self._schemas: dict[str, int] = {}
        self._chunk_first_ns: int | None = None
        self._chunk_bytes = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self.message_count = 0
        self.chunks_flushed = 0
        if metadata:
            self.add_metadata(RUN_METADATA, metadata)

    # channels and metadata

    def add_channel(self, topic: str, type_name: str, qos: str | None = None) -> int:
        """Register a topic (once); qos: offered_qos_profiles YAML (default qos_yaml())."""
        with self._lock:
            if topic in self._channels:
                ch = self._channels[topic]
                if ch.type_name != type_name:
                    raise ValueError(f"{topic} already registered as {ch.type_name}, not {type_name}")
                return ch.id
            schema_id = self._schemas.get(type_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(type_name, "ros2msg",
                                                         message_definition(type_name).encode())
                self._schemas[type_name] = schema_id
            cid = self._writer.register_channel(topic, "cdr", schema_id,
                                                {"offered_qos_profiles": qos or qos_yaml()})
            self._channels[topic] = _Channel(cid, topic, type_name, schema_id)
            return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # messages

    def write_serialized(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> bool:
        """Write one CDR message (e.g. a raw=True subscription's bytes) on a registered topic;
        True (taken: PipedRunWriter's answer, which may refuse)."""
        ch = self._channels.get(topic)
        if ch is None:
            raise KeyError(f"topic {topic} not registered (add_channel first)")
        log_time_ns = int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError("write to a closed McapRunWriter")
            self._writer.add_message(ch.id, log_time_ns, data,
                                     log_time_ns if publish_time_ns is None else int(publish_time_ns), ch.sequence)
            ch.sequence += 1
            ch.count += 1
            self.message_count += 1
            self._chunk_bytes += len(data) + 31
            if self._chunk_first_ns is None:
                self._chunk_first_ns = log_time_ns
            if (self._chunk_bytes >= self.chunk_size
                    or (self.flush_period_ns is not None and log_time_ns - self._chunk_first_ns >= self.flush_period_ns)
                    or (self.flush_wall_s is not None and time.monotonic() - self._last_flush >= self.flush_wall_s)):
                self._flush_locked()
        return True

    def write_message(self, topic: str, message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Encode a message (dict or object with the type's fields) to CDR from the channel's
        schema with mcap_ros2's encoder, and write it."""
        self.write_serialized(topic, self.encode(topic, message), log_time_ns, publish_time_ns)

    def encode(self, topic: str, message) -> bytes:
        ch = self._channels[topic]
        if ch.encoder is None:
            ch.encoder = cdr_encoder(ch.type_name)
        return ch.encoder(message)

    # flushing and closing

    def _flush_locked(self) -> None:
        if self._chunk_first_ns is not None:
            self._writer.flush()  # closes the chunk; writes it and its message index
            self.chunks_flushed += 1
        self._chunk_first_ns = None
        self._chunk_bytes = 0
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Close the open chunk and write it now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def flush_if_due(self) -> bool:
        """flush() if `flush_wall_s` passed since the last one (call from a timer)."""
        with self._lock:
            due = (not self._closed and self._chunk_first_ns is not None and self.flush_wall_s is not None
                   and time.monotonic() - self._last_flush >= self.flush_wall_s)
            if due:
                self._flush_locked()
            return due

    def counts(self) -> dict[str, int]:
        return {topic: ch.count for topic, ch in self._channels.items()}

    def close(self, end_metadata: dict[str, str] | None = None) -> dict[str, int]:
        """Write `end_metadata` (as avic_run_end), the summary and the indexes; close the file."""
        with self._lock:
            if self._closed:
                return self.counts()
            if end_metadata:
                self._writer.add_metadata(RUN_END_METADATA, {str(k): str(v) for k, v in end_metadata.items()})
            self._writer.finish()
            self._file.close()
            self._closed = True
        return self.counts()

    def abandon(self) -> None:
        """Close the file as it is, without a summary (a write failed: what reached the disk is
        left for avic_sim.recording.recover)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._file.close()
            except OSError:
                pass

    def __enter__(self) -> "McapRunWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
