"""Run recordings in MCAP (ROS 2 profile), written by the batch simulator and the ROS recorder.

A recording holds the topics of docs/topics.md exactly as the ROS graph carries them: schema
encoding `ros2msg` (the concatenated .msg text rosbag2 stores), message encoding `cdr`, channel
metadata `offered_qos_profiles` (rosbag2's YAML), and one metadata record `avic_run` (scenario,
node parameters, package version, git commit, start time) from which the run's metrics and
figures are rebuilt. No rclpy import: the batch simulator encodes with mcap_ros2.

Crash safety (McapRunWriter): a chunk is closed and written to the OS as soon as it spans
`flush_period_ns` of log time (100 ms), `flush_wall_s` of wall time (100 ms) or `chunk_size`
bytes, and the file object is unbuffered, so a `kill -9` loses only the open chunk: at most
~100 ms of messages. `recover()` turns such a truncated file into a complete, indexed one.

Reading: `iter_messages()` streams decoded messages chunk by chunk (also through a truncated
file); `series_from_mcap()` is the fast path for analysis: one streaming pass that takes each
chunk's message index to gather the payloads of a topic with numpy and parses the CDR of these
fixed-layout messages (constant frame_id and joint names) as numpy structured arrays, decoding
with mcap_ros2 only the messages that do not fit the layout. Every reader checks each chunk's
CRC (0: not computed, accepted): the readers stop at a corrupt chunk and name it (CorruptChunk),
`recover()` drops it and keeps the valid chunks after it. `recording_status()` says whether a
file holds its whole run (closed, no corrupt chunk, every step up to the run's last).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import os
import re
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import zlib
from datetime import datetime, timedelta, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import lz4.frame
import numpy as np
import yaml
import zstandard
from mcap.exceptions import EndOfFile, McapError, UnsupportedCompressionError
from mcap.reader import SeekingReader
from mcap.records import (Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex,
                          Metadata, Schema)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from avic_control.scenario import build_arm, load_scenario
from avic_control.topics import BASE_FRAME, CDR_STAMP, FRAMES, OPTIONAL_TOPICS, TOPICS, stamp_ns
from avic_sim.run_log import RunLog

RUN_METADATA = "avic_run"
RUN_END_METADATA = "avic_run_end"
METADATA_FORMAT = "avic_run/1"

FLUSH_PERIOD_NS = 100_000_000
FLUSH_WALL_S = 0.1
CHUNK_SIZE = 256 * 1024

# --- message definitions (ros2msg, as rosbag2 stores them) -----------------------------------

_PRIMITIVES = frozenset(("bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"))
_SEPARATOR = "=" * 80


def _split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'Type')."""
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a ROS 2 message type name: {type_name!r} (expected pkg/msg/Type)")


def _share_candidates(pkg: str) -> list[Path]:
    """<prefix>/share/<pkg> of the prefix that holds the python package `pkg`, then the
    AMENT_PREFIX_PATH prefixes, then sys.prefix (a venv with the PyPI ROS wheels)."""
    out = []
    try:
        spec = importlib.util.find_spec(pkg)  # locates the package without importing it
    except (ImportError, ValueError):
        spec = None
    locations = list(spec.submodule_search_locations or []) if spec else []
    for loc in locations:
        for parent in Path(loc).resolve().parents:
            out.append(parent / "share" / pkg)
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        out.append(Path(prefix) / "share" / pkg)
    out.append(Path(sys.prefix) / "share" / pkg)
    return out


@functools.lru_cache(maxsize=None)
def _msg_text(pkg: str, name: str) -> str:
    for share in _share_candidates(pkg):
        path = share / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise FileNotFoundError(f"no message definition {pkg}/msg/{name}.msg (looked in "
                            f"{', '.join(str(p / 'msg') for p in _share_candidates(pkg))})")


def _dependencies(text: str, pkg: str) -> set[str]:
    """Complex field types of a .msg text as 'pkg/Type' (unqualified: same package;
    `Header`: std_msgs/Header)."""
    deps = set()
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = re.sub(r"\[[^\]]*\]$", "", line.split()[0]).split("<=")[0]
        if field_type in _PRIMITIVES:
            continue
        if "/" in field_type:
            dep_pkg, dep_name = _split_type(field_type)
        elif field_type == "Header":
            dep_pkg, dep_name = "std_msgs", "Header"
        else:
            dep_pkg, dep_name = pkg, field_type
        deps.add(f"{dep_pkg}/{dep_name}")
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The full `ros2msg` schema text of a type, as rosbag2 writes it: the type's .msg text,
    then for each dependency (depth first, each once, in sorted order) a line of 80 '=',
    `MSG: pkg/Type` and its text."""
    seen: set[str] = set()

    def text_of(pkg: str, name: str) -> str:
        text = _msg_text(pkg, name)
        for dep in sorted(_dependencies(text, pkg)):
            if dep not in seen:
                seen.add(dep)
                text += f"\n{_SEPARATOR}\nMSG: {dep}\n" + text_of(*_split_type(dep))
        return text

    return text_of(*_split_type(type_name))


def qos_yaml(reliability: str = "reliable", durability: str = "volatile", history: str = "keep_last",
             depth: int = 1000, publishers: int = 1) -> str:
    """`offered_qos_profiles` as rosbag2 (metadata version 9, Jazzy) writes it: one entry per
    publisher, policy names as strings, infinite deadline/lifespan/lease. The default depth is
    the nodes' (avic_control.ros.messages.PUBLISH_DEPTH)."""
    inf = "\n    sec: 9223372036\n    nsec: 854775807"
    entry = (f"- history: {history}\n  depth: {int(depth)}\n  reliability: {reliability}\n"
             f"  durability: {durability}\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: automatic\n"
             f"  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false")
    return "\n".join([entry] * max(int(publishers), 1))


# --- run metadata ----------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _git_info() -> tuple[str, str]:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5, check=True).stdout
        return commit or "unknown", "true" if status.strip() else "false"
    except (OSError, subprocess.SubprocessError):
        return "unknown", "unknown"


def package_version() -> str:
    try:
        return version("avic")
    except PackageNotFoundError:
        return "unknown"


def _json(obj) -> str:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    return json.dumps(obj, default=default, sort_keys=True)


def run_metadata(scenario=None, controller: str | None = None, ik: str | None = None,
                 nodes: dict | None = None, source: str = "ros", start_time: datetime | None = None,
                 **extra) -> dict[str, str]:
    """The `avic_run` metadata record (string -> string, as MCAP requires).

    scenario: an avic_control.scenario.Scenario (its merged raw dict is stored, so analysis
    rebuilds the exact scenario, overrides included) or a scenario name. nodes: every node's
    parameters, {node name: {parameter: value}}, stored as JSON. extra: more keys (str()'d,
    dicts and lists as JSON), e.g. wall_time_s.
    """
    commit, dirty = _git_info()
    start = start_time or datetime.now(timezone.utc)
    out = {
        "format": METADATA_FORMAT,
        "source": source,
        "scenario": getattr(scenario, "name", scenario) or "",
        "controller": controller or "",
        "ik": ik or "",
        "nodes": _json(nodes or {}),
        "package_version": package_version(),
        "git_commit": commit,
        "git_dirty": dirty,
        "start_time": start.isoformat(timespec="milliseconds"),
    }
    if hasattr(scenario, "raw"):
        out["scenario_raw"] = _json(scenario.raw)
        out["control_period_s"] = repr(float(scenario.control_period_s))
    for key, value in extra.items():
        out[key] = value if isinstance(value, str) else _json(value) if isinstance(value, (dict, list, tuple)) \
            else repr(value) if isinstance(value, float) else str(value)
    return out


def parse_run_metadata(metadata: dict[str, dict[str, str]]) -> dict:
    """avic_run (and avic_run_end, which wins) with the JSON fields decoded."""
    run = dict(metadata.get(RUN_METADATA, {}))
    run.update(metadata.get(RUN_END_METADATA, {}))
    for key in ("nodes", "scenario_raw"):
        if key in run:
            run[key] = json.loads(run[key])
    for key in ("wall_time_s", "control_period_s", "stop_after_s"):
        if run.get(key) not in (None, ""):
            run[key] = float(run[key])
    return run


def scenario_from_metadata(run: dict):
    """The Scenario a recording was made with: its stored raw dict through load_scenario
    (same validation and defaults), else the shipped scenario of that name."""
    raw, name = run.get("scenario_raw"), run.get("scenario") or "recorded"
    if raw is None:
        if not run.get("scenario"):
            raise ValueError("the recording has no avic_run metadata naming its scenario")
        warnings.warn(f"recording has no scenario_raw; using the shipped scenario {name!r}", stacklevel=2)
        return load_scenario(name)

    with tempfile.TemporaryDirectory(prefix="avic-scenario-") as tmp:
        path = Path(tmp) / f"{name}.yaml"
        path.write_text(yaml.safe_dump(raw, sort_keys=False))
        return load_scenario(path)


# --- writing -------------------------------------------------------------------------------

def _default_compression() -> str:
    for name, module in (("zstd", "zstandard"), ("lz4", "lz4")):
        if importlib.util.find_spec(module) is not None:
            return name
    return "none"


class _DirectFile:
    """Unbuffered binary file for mcap's Writer: every write reaches the OS at once, so a
    killed process leaves all completed records on disk (mcap wraps a RawIOBase in a
    BufferedWriter, which would hold back up to 8 KiB)."""

    def __init__(self, path: Path, exclusive: bool = False):
        self._file = open(path, "xb" if exclusive else "wb", buffering=0)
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
                 metadata: dict[str, str] | None = None):
        compression = _default_compression() if compression is None else compression
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                 "": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.path = Path(path)
        self.compression = compression or "none"
        self.chunk_size = int(chunk_size)
        self.flush_period_ns = flush_period_ns
        self.flush_wall_s = flush_wall_s
        self._file = _DirectFile(self.path)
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

    def write_serialized(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one CDR message (e.g. a raw=True subscription's bytes) on a registered topic."""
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

    def __enter__(self) -> "McapRunWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@functools.lru_cache(maxsize=None)
def cdr_encoder(type_name: str):
    """mcap_ros2's CDR encoder for a type (from its ros2msg schema): message -> bytes."""
    return serialize_dynamic(type_name, message_definition(type_name))[type_name]


@functools.lru_cache(maxsize=None)
def cdr_decoder(type_name: str, schema_text: str | None = None):
    """mcap_ros2's CDR decoder for a type: bytes -> message object."""
    return generate_dynamic(type_name, schema_text or message_definition(type_name))[type_name]


# --- fixed-layout CDR: numpy encode/decode of whole columns ----------------------------------

class _Layout:
    """Byte layout of a little-endian CDR message whose strings and sequence lengths are fixed:
    a template with the constant bytes and the offsets of the numeric fields. Alignment as
    mcap_ros2 and Fast-CDR: each primitive on its size, counted after the 4-byte header."""

    def __init__(self):
        self.template = bytearray(b"\x00\x01\x00\x00")
        self.fields: list[tuple[str, str, int, int]] = []  # name, dtype, count, offset
        self._const = []

    def _align(self, size: int) -> None:
        pad = (-(len(self.template) - 4)) % size
        self.template += b"\x00" * pad

    def const_u32(self, value: int) -> None:
        self._align(4)
        self._const.append((len(self.template), 4))
        self.template += struct.pack("<I", value)

    def const_string(self, value: str) -> None:
        data = value.encode() + b"\x00"
        self.const_u32(len(data))
        self._const.append((len(self.template), len(data)))
        self.template += data

    def field(self, name: str, dtype: str, count: int = 1) -> None:
        if count == 0:
            return
        size = np.dtype(dtype).itemsize
        self._align(size)
        self.fields.append((name, dtype, count, len(self.template)))
        self.template += b"\x00" * (size * count)

    def header(self, frame_id: str) -> None:
        self.field("sec", "<i4")
        self.field("nanosec", "<u4")
        self.const_string(frame_id)

    def f64_sequence(self, name: str, n: int) -> None:
        self.const_u32(n)
        self.field(name, "<f8", n)

    @functools.cached_property
    def dtype(self) -> np.dtype:
        return np.dtype({"names": [f[0] for f in self.fields],
                         "formats": [(f[1], (f[2],)) if f[2] > 1 or f[0] in _VECTOR_FIELDS else f[1]
                                     for f in self.fields],
                         "offsets": [f[3] for f in self.fields], "itemsize": len(self.template)})

    @functools.cached_property
    def const_ranges(self) -> list[tuple[int, int]]:
        """Merged [start, stop) byte ranges of the constant parts (header, lengths, strings)."""
        out = []
        for start, n in [(0, 4)] + sorted(self._const):
            if out and out[-1][1] == start:
                out[-1] = (out[-1][0], start + n)
            else:
                out.append((start, start + n))
        return out

    def encode(self, n: int, **columns) -> list[bytes]:
        """n messages from column arrays (one row per message) -> list of payloads."""
        size = len(self.template)
        buf = np.empty((n, size), dtype=np.uint8)
        buf[:] = np.frombuffer(bytes(self.template), dtype=np.uint8)
        rec = buf.view(self.dtype).reshape(n)
        for name, value in columns.items():
            rec[name] = value
        raw = buf.tobytes()
        return [raw[i:i + size] for i in range(0, n * size, size)]

    def decode(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, size) uint8 rows -> (structured records, mask of rows whose constant bytes match)."""
        tmpl = np.frombuffer(bytes(self.template), dtype=np.uint8)
        ok = np.ones(len(rows), dtype=bool)
        for a, b in self.const_ranges:
            ok &= np.all(rows[:, a:b] == tmpl[a:b], axis=1)
        return np.ascontiguousarray(rows).view(self.dtype).reshape(len(rows)), ok


_VECTOR_FIELDS = ("position", "velocity", "effort", "v", "w", "p")


def _layout_stamped(kind: str, frame_id: str) -> _Layout:
    lay = _Layout()
    lay.header(frame_id)
    lay.field(*{"wrench": ("w", "<f8", 6), "vector3": ("v", "<f8", 3), "pose": ("p", "<f8", 7)}[kind])
    return lay


def _layout_joint_state(frame_id: str, names: list[str], n_pos: int, n_vel: int, n_eff: int) -> _Layout:
    lay = _Layout()
    lay.header(frame_id)
    lay.const_u32(len(names))
    for name in names:
        lay.const_string(name)
    lay.f64_sequence("position", n_pos)
    lay.f64_sequence("velocity", n_vel)
    lay.f64_sequence("effort", n_eff)
    return lay


def _layout_clock() -> _Layout:
    lay = _Layout()
    lay.field("sec", "<i4")
    lay.field("nanosec", "<u4")
    return lay


def _layout_float64() -> _Layout:
    lay = _Layout()
    lay.field("data", "<f8")
    return lay


def _string_payload(value: str) -> bytes:
    data = value.encode() + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(data)) + data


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
    return {}


def _sample_layout(type_name: str, m) -> _Layout | None:
    stamped = {"geometry_msgs/msg/WrenchStamped": "wrench", "geometry_msgs/msg/Vector3Stamped": "vector3",
               "geometry_msgs/msg/PoseStamped": "pose"}
    if type_name in stamped:
        return _layout_stamped(stamped[type_name], m.header.frame_id)
    if type_name == "sensor_msgs/msg/JointState":
        return _layout_joint_state(m.header.frame_id, list(m.name), len(m.position), len(m.velocity),
                                   len(m.effort))
    if type_name == "rosgraph_msgs/msg/Clock":
        return _layout_clock()
    if type_name == "std_msgs/msg/Float64":
        return _layout_float64()
    return None


def _stamp_of(type_name: str, m) -> tuple[int, int] | None:
    if type_name == "rosgraph_msgs/msg/Clock":
        return m.clock.sec, m.clock.nanosec
    header = getattr(m, "header", None)
    return (header.stamp.sec, header.stamp.nanosec) if header is not None else None


# --- batch runs -> MCAP ------------------------------------------------------------------------

def stamps_ns(t) -> np.ndarray:
    """Integer ns stamps of a run's times t = seconds(stamp_ns); checked to round-trip exactly."""
    t = np.asarray(t, dtype=float)
    ns = np.rint(t * 1e9).astype(np.int64)
    if not np.array_equal(ns / 1e9, t):
        raise ValueError("run times are not whole nanoseconds (t = stamp_ns / 1e9)")
    return ns


def _sec_nsec(ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (ns // 1_000_000_000).astype(np.int32), (ns % 1_000_000_000).astype(np.uint32)


def tool_kinematics(arm, q) -> tuple[np.ndarray, np.ndarray]:
    """Tool position x (N, 2) and manipulability w (N,) of joint rows q, vectorised.

    Float for float what `arm.fk(qi)` and `arm.manipulability(qi)` give row by row (the batch
    simulator's RunLog.x and .manipulability), as it repeats PlanarArm's arithmetic in the
    same order: phi = cumsum(q); chain sums C_i, S_i accumulated from the tip down;
    G = [[a, b], [b, d]] summed over the links; w = sqrt(max(a d - b^2, 0)). A sample of rows
    is checked against the per-row functions; if PlanarArm's arithmetic has changed and any
    differs, every row is done row by row (exact, ~2.5 us per call and row).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros(0)
    lengths = np.asarray(arm.lengths, dtype=float).tolist()
    phi = np.cumsum(q, axis=1)
    n = q.shape[1]
    C, S = np.empty_like(phi), np.empty_like(phi)
    c = s = np.zeros(len(q))
    for i in range(n - 1, -1, -1):
        c = c + lengths[i] * np.cos(phi[:, i])
        s = s + lengths[i] * np.sin(phi[:, i])
        C[:, i], S[:, i] = c, s
    a = b = d = np.zeros(len(q))
    for i in range(n):
        a = a + S[:, i] * S[:, i]
        b = b - S[:, i] * C[:, i]
        d = d + C[:, i] * C[:, i]
    det = a * d - b * b
    x = np.stack([C[:, 0], S[:, 0]], axis=1)
    w = np.sqrt(np.where(det < 0.0, 0.0, det))  # max(det, 0.0) of the per-row code, NaN kept
    rows = np.unique(np.r_[0, len(q) - 1, np.linspace(0, len(q) - 1, 64).astype(int)])

    def same(i):
        wi = arm.manipulability(q[i])
        return np.array_equal(arm.fk(q[i]), x[i], equal_nan=True) and (wi == w[i] or (wi != wi and w[i] != w[i]))

    if not all(same(i) for i in rows):
        x = np.array([arm.fk(qi) for qi in q])
        w = np.array([arm.manipulability(qi) for qi in q])
    return x, w


def write_run_mcap(log, path, metadata: dict | None = None, block: int = 2000, **writer_options) -> dict[str, int]:
    """Write a batch RunLog as the ROS graph would have published it: every topic of TOPICS,
    stamped t_k, log and publish time t_k, frames as FRAMES. metadata: extra avic_run keys.
    Returns the message count per topic."""
    sc = log.scenario
    ns = stamps_ns(log.t)
    n_steps = len(ns)
    n_joints = log.q.shape[1]
    names = [f"joint{i + 1}" for i in range(n_joints)]
    dt = sc.control_period_s
    # The IK resolver's qd_cmd: (q_cmd(t_k) - q_cmd(t_k-1)) / dt, starting from the plant's q.
    q_prev = np.vstack([log.q[:1], log.q_cmd[:-1]])
    qd_cmd = (log.q_cmd - q_prev) / dt
    _, w_cmd = tool_kinematics(build_arm(sc), log.q_cmd)
    started = datetime.now(timezone.utc) - timedelta(seconds=float(log.wall_time_s or 0.0))
    meta = run_metadata(sc, log.controller, log.ik, nodes={"avic_sim.simulator": {
        "scenario": sc.name, "controller": log.controller, "ik": log.ik,
        "duration_s": float(log.t[-1] - log.t[0]), "use_sim_time": True}},
        source="batch", start_time=started, wall_time_s=float(log.wall_time_s))
    meta.update({k: v if isinstance(v, str) else _json(v) for k, v in (metadata or {}).items()})

    frame = {topic: FRAMES.get(topic, BASE_FRAME) for topic in TOPICS}
    lay_js = _layout_joint_state(frame["/joint_states"], names, n_joints, n_joints, n_joints)
    lay_cmd = _layout_joint_state(frame["/joint_command"], names, n_joints, n_joints, 0)
    lay_w = {t: _layout_stamped("wrench", frame[t]) for t in
             ("/ft_sensor/raw", "/wrench", "/impedance_controller/desired_wrench")}
    lay_v = {t: _layout_stamped("vector3", frame[t]) for t in
             ("/impedance_controller/force_error", "/impedance_controller/psi")}
    lay_pose = _layout_stamped("pose", frame["/commanded_pose"])
    lay_clock, lay_f64 = _layout_clock(), _layout_float64()
    mode_bytes = {m: _string_payload(str(m)) for m in np.unique(np.asarray(log.mode, dtype=str))}

    def pad6(a2):
        out = np.zeros((len(a2), 6))
        out[:, :2] = a2
        return out

    def pad3(a2):
        out = np.zeros((len(a2), 3))
        out[:, :2] = a2
        return out

    options = {"flush_wall_s": None} | writer_options  # a batch file's layout is deterministic
    with McapRunWriter(path, metadata=meta, **options) as writer:
        for topic, type_name in TOPICS.items():
            writer.add_channel(topic, type_name)
        for a in range(0, n_steps, block):
            b = min(a + block, n_steps)
            n = b - a
            sec, nsec = _sec_nsec(ns[a:b])
            st = {"sec": sec, "nanosec": nsec}
            pose = np.zeros((n, 7))
            pose[:, :2] = log.x_c[a:b]
            pose[:, 6] = 1.0
            wrench = np.asarray(log.wrench[a:b], dtype=float)
            payloads = {
                "/clock": lay_clock.encode(n, **st),
                "/joint_states": lay_js.encode(n, **st, position=log.q[a:b], velocity=log.qd[a:b],
                                               effort=log.effort[a:b]),
                "/ft_sensor/raw": lay_w["/ft_sensor/raw"].encode(n, **st, w=log.raw_wrench[a:b]),
                "/wrench": lay_w["/wrench"].encode(n, **st, w=wrench),
                "/commanded_pose": lay_pose.encode(n, **st, p=pose),
                "/impedance_controller/desired_wrench":
                    lay_w["/impedance_controller/desired_wrench"].encode(n, **st, w=pad6(log.f_d[a:b])),
                "/impedance_controller/force_error":
                    lay_v["/impedance_controller/force_error"].encode(n, **st, v=pad3(-wrench[:, :2] - log.f_d[a:b])),
                "/impedance_controller/psi": lay_v["/impedance_controller/psi"].encode(n, **st, v=pad3(log.psi[a:b])),
                "/impedance_controller/mode": [mode_bytes[str(m)] for m in log.mode[a:b]],
                "/joint_command": lay_cmd.encode(n, **st, position=log.q_cmd[a:b], velocity=qd_cmd[a:b]),
                "/ik_resolver/manipulability": lay_f64.encode(n, data=w_cmd[a:b]),
            }
            columns = [payloads[topic] for topic in TOPICS]
            topics = list(TOPICS)
            write = writer.write_serialized
            for i in range(n):
                stamp = int(ns[a + i])
                for topic, col in zip(topics, columns):
                    write(topic, col[i], stamp, stamp)
        return writer.counts()


# --- reading: decoded messages ---------------------------------------------------------------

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


def _crc_mismatch(stored: int, computed: int) -> str:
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
            reason = (_crc_mismatch(exc.expected, exc.actual) if isinstance(exc, CRCValidationError)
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

    out = _DirectFile(out_path, exclusive=True)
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
                    writer = Writer(out, compression=kinds[_default_compression()])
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


# --- reading: fast columns for analysis ------------------------------------------------------

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x06, 0x07, 0x0C, 0x0F
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time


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


class _TopicColumns:
    """Payloads and log times of one topic, parsed into column arrays (numpy structured views
    of the fixed layout; mcap_ros2 for the rows that do not fit it and for strings)."""

    BATCH_BYTES = 1 << 20

    def __init__(self, topic: str, type_name: str, schema_text: str):
        self.topic, self.type_name = topic, type_name
        self.decoder = cdr_decoder(type_name, schema_text)
        self.layout: _Layout | None = None
        self.is_string = type_name == "std_msgs/msg/String"
        self._rows: list[np.ndarray] = []  # (n, L) uint8 blocks in the layout's size
        self._pending = 0
        self._log: list[np.ndarray] = []
        self._parts: list[dict] = []  # parsed batches: column -> array
        self._str_cache: dict[bytes, str] = {}  # std_msgs/String: a few distinct values
        self._str_values: list[str] = []
        self._str_log: list[int] = []

    def add_rows(self, rows: np.ndarray, log_ns: np.ndarray) -> None:
        if self.layout is None:
            self.add_blobs([r.tobytes() for r in rows], log_ns)
            return
        self._rows.append(rows)
        self._log.append(np.asarray(log_ns, dtype=np.int64))
        self._pending += rows.nbytes
        if self._pending >= self.BATCH_BYTES:  # blocks come per scan batch: parsed at once
            self._parse()

    def add_blobs(self, payloads: list, log_ns) -> None:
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
            self._str_log.extend(np.asarray(log_ns, dtype=np.int64).tolist())
            return
        if self.layout is None:
            self.layout = _sample_layout(self.type_name, self.decoder(bytes(payloads[0])))
        size = len(self.layout.template) if self.layout is not None else -1
        if self.layout is not None and all(len(p) == size for p in payloads):
            rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), size)
            self.add_rows(rows, log_ns)
            return
        self._parse()
        self._parts.append(self._generic(payloads, np.asarray(log_ns, dtype=np.int64)))

    def _generic(self, payloads: list, log_ns: np.ndarray) -> dict:
        """Decode with mcap_ros2 (rows that do not fit the fixed layout, and strings)."""
        cols: dict[str, list] = {"log_ns": list(log_ns), "sec": [], "nanosec": []}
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
        log_ns = np.concatenate(self._log) if len(self._log) > 1 else self._log[0]
        self._rows, self._log, self._pending = [], [], 0
        rec, ok = self.layout.decode(rows)
        part = {"log_ns": log_ns}
        for name in rec.dtype.names:
            part[name] = np.array(rec[name])
        part = _stamp_part(part)
        if not ok.all():  # e.g. another frame_id: decode those rows one by one
            bad = np.flatnonzero(~ok)
            fixed = self._generic([rows[i].tobytes() for i in bad], log_ns[bad])
            for name in part:
                if name in fixed:
                    part[name][bad] = fixed[name]
        self._parts.append(part)

    def _strings(self) -> dict:
        out = {"log_ns": np.array(self._str_log, dtype=np.int64), "data": np.array(self._str_values, dtype=object)}
        self._str_values, self._str_log = [], []
        return out

    def columns(self) -> dict:
        if self.is_string:
            return self._strings()
        self._parse()
        parts = [p for p in self._parts if len(p["log_ns"])]
        if not parts:
            return {"log_ns": np.zeros(0, dtype=np.int64)}
        self._parts = []  # consumed: the columns replace the parts
        keys = [k for k in parts[0] if all(k in p for p in parts)]
        out = {}
        for k in keys:
            out[k] = np.concatenate([p.pop(k) for p in parts]) if len(parts) > 1 else parts[0].pop(k)
        return out


class _BadChunk(ValueError):
    """A chunk whose records do not decompress or do not match their CRC (the reason)."""


class _FastScan:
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
        """Records in buf[start:stop] one by one; messages go to `found` as (channel, offset, log time)."""
        pos = start
        while pos + 9 <= stop:
            op = buf[pos]
            (length,) = _U64.unpack_from(buf, pos + 1)
            end = pos + 9 + length
            if end > stop:
                break
            if op == _OP_MESSAGE:
                cid, _seq, log_ns, _pub = _MSG_HEAD.unpack_from(buf, pos + 9)
                found.append((cid, pos, log_ns))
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
            raise _BadChunk(_crc_mismatch(crc, zlib.crc32(data)))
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
                per_channel.setdefault(cid, []).append(e)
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
                per_channel[cid] = [e for e in per_channel[cid] if not drop[np.searchsorted(bases, e[0, 1], "right") - 1]]
        if found:
            f = np.array(found, dtype=np.int64).reshape(-1, 3)
            for cid in np.unique(f[:, 0]).tolist():
                sel = f[:, 0] == cid
                per_channel.setdefault(cid, []).append(np.stack([f[sel, 2], f[sel, 1]], axis=1))
        for cid, parts in per_channel.items():
            if not parts:
                continue
            e = np.concatenate(parts) if len(parts) > 1 else parts[0]
            o, t = e[:, 1], e[:, 0]
            if len(o) > 1 and not np.all(o[1:] > o[:-1]):  # file order
                order = np.argsort(o, kind="stable")
                o, t = o[order], t[order]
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

    def scan(self, path) -> "_FastScan":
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


SERIES_TOPICS = ("/wrench", "/impedance_controller/desired_wrench", "/joint_states", "/impedance_controller/psi",
                 "/impedance_controller/mode", "/commanded_pose", "/joint_command", "/ft_sensor/raw")


def _keep_last(stamps: np.ndarray) -> np.ndarray:
    """Indices that sort by stamp and keep the last message of each stamp (republished steps)."""
    if len(stamps) < 2 or np.all(stamps[1:] > stamps[:-1]):
        return np.arange(len(stamps))
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, dtype=bool)
    return order[last]


def _align_stamped(ref_ns: np.ndarray, cols: dict, key: str, width: int) -> np.ndarray:
    """Rows of cols[key] whose stamp equals each reference stamp (NaN where missing)."""
    out = np.full((len(ref_ns), width), np.nan)
    if key not in cols or not len(cols.get("stamp_ns", ())):
        return out
    values = np.asarray(cols[key], dtype=float)
    values = values[:, None] if values.ndim == 1 else values
    cols_n = min(width, values.shape[1])
    if cols_n == 0:
        return out
    if len(cols["stamp_ns"]) == len(ref_ns) and np.array_equal(cols["stamp_ns"], ref_ns):
        out[:, :cols_n] = values[:, :cols_n]  # one message per step, as the batch writes
        return out
    keep = _keep_last(cols["stamp_ns"])
    stamps, values = cols["stamp_ns"][keep], values[keep]
    i = np.minimum(np.searchsorted(stamps, ref_ns), len(stamps) - 1)
    hit = stamps[i] == ref_ns
    out[hit, :cols_n] = values[i[hit], :cols_n]
    return out


def series_from_mcap(path, topics: Iterable[str] = SERIES_TOPICS) -> dict:
    """The time series of a recorded run, one row per /wrench stamp (one streaming pass).

    t (N,) s from the /wrench stamps (t = seconds(stamp)); wrench (N, 6) /wrench; raw_wrench
    (N, 6) /ft_sensor/raw; f_d (N, 2) /impedance_controller/desired_wrench; q, qd, effort
    (N, n) /joint_states; q_cmd (N, n) /joint_command; x_c (N, 2) /commanded_pose; psi (N, 2);
    all matched to the /wrench stamp (NaN where a step is missing; a republished stamp keeps
    its last message). mode (N,) str: /impedance_controller/mode carries no stamp, so each
    step takes the first mode logged at or after its /wrench message. Also stamp_ns,
    log_time_ns, metadata {name: {key: value}}, run (parse_run_metadata), counts (messages per
    topic in the file), truncated (no summary: the file was not closed) and corrupt (the first
    chunk that failed its CRC, a CorruptChunk, or None): the series stop before it.
    """
    scan = _FastScan(topics).scan(path)
    by_topic = {}
    for cid in list(scan.columns):
        col = scan.columns.pop(cid)
        by_topic[col.topic] = col.columns()
    wrench = by_topic.get("/wrench")
    if wrench is None or not len(wrench.get("stamp_ns", ())):
        before = f" before its {scan.corrupt}" if scan.corrupt else ""
        raise ValueError(f"{path}: no /wrench messages{before}; cannot build the run's time series")
    keep = _keep_last(wrench["stamp_ns"])
    ref = wrench["stamp_ns"][keep]
    n_joints = 0
    js = by_topic.get("/joint_states", {})
    if "position" in js:
        n_joints = js["position"].reshape(len(js["log_ns"]), -1).shape[1]
    out = {
        "t": ref / 1e9,  # avic_control.loop.seconds()
        "stamp_ns": ref,
        "log_time_ns": wrench["log_ns"][keep],
        "wrench": np.asarray(wrench["w"], dtype=float)[keep],
    }
    empty = {}
    out["raw_wrench"] = _align_stamped(ref, by_topic.pop("/ft_sensor/raw", empty), "w", 6)
    out["f_d"] = _align_stamped(ref, by_topic.pop("/impedance_controller/desired_wrench", empty), "w", 2)
    out["psi"] = _align_stamped(ref, by_topic.pop("/impedance_controller/psi", empty), "v", 2)
    out["x_c"] = _align_stamped(ref, by_topic.pop("/commanded_pose", empty), "p", 2)
    for key, name in (("position", "q"), ("velocity", "qd"), ("effort", "effort")):
        out[name] = _align_stamped(ref, js, key, n_joints)
    out["q_cmd"] = _align_stamped(ref, by_topic.pop("/joint_command", empty), "position", n_joints)
    mode = by_topic.get("/impedance_controller/mode", empty)
    if len(mode.get("log_ns", ())):
        order = np.argsort(mode["log_ns"], kind="stable")
        m_log, m_val = mode["log_ns"][order], mode["data"][order]
        i = np.minimum(np.searchsorted(m_log, out["log_time_ns"], side="left"), len(m_log) - 1)
        out["mode"] = np.asarray(m_val[i], dtype=str)
    else:
        out["mode"] = np.full(len(ref), "", dtype=str)
    out["metadata"] = scan.metadata
    out["run"] = parse_run_metadata(scan.metadata)
    out["counts"] = dict(scan.counts)
    out["truncated"] = scan.truncated
    out["corrupt"] = scan.corrupt
    return out


def expected_end_s(run: dict, scenario) -> float | None:
    """The stamp (s) of the last step the run was started for, as AvicNode resolves it: the
    stop_after_s of the node that owned the steps (plant_sim, servo_bridge; in avic_run_end),
    else the recorder's (avic_run), 0 meaning the scenario's duration and < 0 no end (None);
    a batch run's duration."""
    nodes = run.get("nodes") or {}
    owner = next((nodes[n] for n in ("plant_sim", "servo_bridge") if "stop_after_s" in nodes.get(n, {})), None)
    if owner is None and "duration_s" in nodes.get("avic_sim.simulator", {}):
        return float(nodes["avic_sim.simulator"]["duration_s"])
    stop = float((owner or run).get("stop_after_s") or 0.0)
    return None if stop < 0 else stop or float(scenario.duration_s)


def recording_status(t, run: dict, scenario, truncated: bool, corrupt: CorruptChunk | None) -> dict:
    """Whether a recording holds its whole run, and if not why (`notes`, one sentence each).

    complete: the run's owner did not end it as failed (avic_run_end run_failed, from /run_end),
    the file was closed, no chunk is corrupt, its last /wrench step is the run's last
    (expected_end_s), no step is missing from /wrench up to it, and the recorder (avic_run_end
    steps_missing) missed no step on any topic."""
    period = scenario.period_ns
    end_ns = round(float(t[-1]) * 1e9)
    steps, expected = len(t), expected_end_s(run, scenario)
    expected_steps = None if expected is None else round(expected * 1e9) // period + 1
    upto = round(end_ns / period) + 1  # steps 0..upto-1 end at the last recorded one
    gap = max(upto - steps, 0)
    recorder = {k: v for k, v in json.loads(run.get("steps_missing") or "{}").items() if v}
    early = expected_steps is not None and upto < expected_steps
    of = "" if expected is None else f" of {expected:.3f} s"
    notes = [f"the run failed: {run['run_failed']}"] if run.get("run_failed") else []
    if corrupt is not None:
        notes.append(f"{corrupt}; analysed up to it ({end_ns / 1e9:.3f} s{of}); `avic recover` rewrites the "
                     "file without it, keeping the valid chunks after it")
    elif truncated:
        notes.append(f"not closed (truncated): analysed up to its last complete chunk ({end_ns / 1e9:.3f} s{of}); "
                     "`avic recover` makes it a complete file")
    elif early:
        notes.append(f"the run ended early: its last step is at {end_ns / 1e9:.3f} s{of} "
                     f"({upto} of {expected_steps} steps)")
    if gap:
        notes.append(f"{gap} of the {upto} steps up to {end_ns / 1e9:.3f} s are missing from /wrench")
    if recorder:
        notes.append("the recorder missed steps: " + ", ".join(f"{k} {v}" for k, v in sorted(recorder.items())))
    return {"complete": not notes, "end_s": end_ns / 1e9, "expected_end_s": expected, "steps": steps,
            "expected_steps": expected_steps, "steps_missing": gap, "recorder_steps_missing": recorder,
            "truncated": truncated, "corrupt_chunk": None if corrupt is None else corrupt._asdict(), "notes": notes}


def run_log_from_mcap(path):
    """A RunLog of a recorded run (batch or ROS), for run_metrics() and figure_series(): the
    same code that writes metrics.json and the figures of `avic sim --out`.

    x and manipulability come from q through the scenario's arm (tool_kinematics, equal to the
    batch's row-by-row values); columns a recording does not carry (f_tool_true, k_e, and any
    RunLog field added later) are NaN. wall_time_s is the recorded one (0 if unknown)."""
    s = series_from_mcap(path)
    run = s["run"]
    scenario = scenario_from_metadata(run)
    x, w = tool_kinematics(build_arm(scenario), s["q"])
    n = len(s["t"])
    given = {
        "scenario": scenario, "controller": run.get("controller") or "unknown", "ik": run.get("ik") or "unknown",
        "t": s["t"], "q": s["q"], "qd": s["qd"], "effort": s["effort"], "q_cmd": s["q_cmd"], "x": x,
        "x_c": s["x_c"], "wrench": s["wrench"], "f_d": s["f_d"], "psi": s["psi"], "mode": s["mode"],
        "raw_wrench": s["raw_wrench"], "manipulability": w, "wall_time_s": float(run.get("wall_time_s") or 0.0),
        "extra": {"source": str(path), "metadata": s["metadata"], "run": run, "counts": s["counts"],
                  "recording": recording_status(s["t"], run, scenario, s["truncated"], s["corrupt"])},
    }
    kwargs = {}
    for f in dataclasses.fields(RunLog):
        if f.name in given:
            kwargs[f.name] = given[f.name]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs[f.name] = np.full(n, np.nan)
    return RunLog(**kwargs)


__all__ = [
    "TOPICS", "OPTIONAL_TOPICS", "FRAMES", "CorruptChunk", "CorruptChunkError", "McapRunWriter", "RecordedMessage",
    "TruncatedRecordingWarning", "cdr_decoder", "cdr_encoder", "check_mcap_file", "expected_end_s", "is_complete",
    "iter_messages", "iter_raw_messages", "message_definition", "package_version", "parse_run_metadata", "qos_yaml",
    "read_metadata", "recording_status", "recover", "run_log_from_mcap", "run_metadata", "scenario_from_metadata",
    "series_from_mcap", "stamp_ns", "stamps_ns", "tool_kinematics", "write_run_mcap",
]
