"""Replay of a recorded run (MCAP) into a live ROS graph: what to publish, in which order, when.

`avic replay RUN.mcap` republishes the recorded CDR bytes as they are (no decoding, no
re-encoding), so a node can be re-run against a recorded input stream, e.g. /wrench into a
fresh impedance_controller with other gains. This module holds the plan and is ROS-free
(unit-tested without a graph); the thin node that publishes it is avic_sim/nodes/replayer.py.

Two ways to replay:

- timed (default): each message at its recorded wall offset divided by `rate`. The offset is
  the receive time since the first replayed message (`timing="wall"`: the wall clock of the
  recording, as the recorder received it: the records' publish times, recording.run_clock) or
  the header stamp since the first stamp
  (`timing="stamp"`: the simulated time; an unstamped message takes the stamp before it).
  rate 0: as fast as possible, without flow control (a consumer's queue, depth 10 in the avic
  nodes, can overflow). With `clock`, /clock(t) is published just before the first message
  stamped t (the clock never goes back), so use_sim_time consumers follow the recording.
- lockstep (`wait_for` topics given): the messages are grouped into steps by header stamp,
  in stamp order (a message logged up to REORDER_STEPS steps late still joins its step);
  step k is /clock(t_k) (with `clock`), then the step's messages in file order. The next step goes out once every `wait_for` topic has answered: a message stamped
  t_k or later (an unstamped topic: any new message). Unanswered steps are resent after
  `resend_timeout_s`, as plant_sim resends, and the avic nodes answer a resent stamp with
  their cached output, so the replay is as deterministic as the recorded lockstep run. A
  topic's second message of one stamp (the recorder records the graph's resends) and
  messages of a step already sent are dropped (`stats`). rate > 0 also paces the
  steps: step k not before (t_k - t_0) / rate of wall time.

With `out`, the replayer writes what it published and the `wait_for` answers it received
(raw, on the run's clock with the wall clock of receipt as publish time, as the recorder writes) to a new MCAP: the answers are
flow-controlled by the lockstep, so none is lost to a slow reader. That file is a recording
`avic analyze` reads: it carries the source's run records (`avic_run`, `avic_run_end`:
scenario, controller, ik, period, node parameters, how the run ended; `ReplayPlan.run_records`)
as they are, and the replay's own apart (`avic_replay`, `avic_replay_end`). The messages keep
their recorded bytes and so their original header stamps; their log times are the replay's
wall clock, in the order published. Analysed, a replay of every recorded topic thus gives the
original run's metrics; a replay of some topics into fresh nodes, the run those nodes made on
the recorded input, under the recorded run's metadata.

Reading streams the file chunk by chunk, each chunk CRC-checked (memory: one chunk); a
truncated file (its writer was killed) is replayed up to its last complete chunk, with a
TruncatedRecordingWarning; a corrupt chunk stops the replay (CorruptChunkError).
"""
from __future__ import annotations

import dataclasses
import heapq
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema

from avic_control import yaml_loader
from avic_ros.topics import CDR_HEADER, CDR_STAMP, OPTIONAL_TOPICS, TOPICS, stamp_ns
from avic_sim.recording.metadata import RUN_END_METADATA, RUN_METADATA
from avic_sim.recording.reader import (checked_records, is_complete, iter_raw_messages, read_metadata,
                                       stream_errors)
from avic_sim.recording.schemas import is_stamped, schema_is_stamped

CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"


class ReplayError(ValueError):
    """Bad input to a replay (missing file, unknown topic, bad option): `avic replay` exits 2."""


@dataclasses.dataclass(frozen=True)
class Qos:
    """A publisher's QoS as policy names (rosbag2's offered_qos_profiles words)."""

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 1000  # the nodes' PUBLISH_DEPTH (and recording.schemas.qos_yaml's default)


class ChannelInfo(NamedTuple):
    topic: str
    type_name: str
    stamped: bool      # the CDR starts with a header stamp (or is a Clock)
    qos: Qos           # as recorded (first publisher of offered_qos_profiles)
    count: int | None  # messages in the file (None: no summary, a truncated file)


class Record(NamedTuple):
    """One recorded message, raw."""

    topic: str
    received_ns: int   # the wall clock at which the recorder took it (publish time, run_clock)
    stamp_ns: int | None
    data: bytes


class Event(NamedTuple):
    """One publish of a timed replay, `offset_ns` of wall time after the start."""

    offset_ns: int
    topic: str
    data: bytes


class Step(NamedTuple):
    """One lockstep step: publish `messages` ((topic, data), /clock first), then wait for the answers."""

    stamp_ns: int
    offset_ns: int  # not before this wall time after the start (0: unpaced)
    messages: tuple[tuple[str, bytes], ...]


# --- CDR and schema helpers ------------------------------------------------------------------

def clock_cdr(ns: int) -> bytes:
    """rosgraph_msgs/msg/Clock(clock=ns) as CDR (what rclpy would serialise)."""
    return CDR_HEADER + CDR_STAMP.pack(int(ns // 1_000_000_000), int(ns % 1_000_000_000))


def parse_qos(metadata_yaml: str | None) -> Qos:
    """The first publisher's policies of an `offered_qos_profiles` entry; defaults (reliable,
    volatile, keep_last 10: what the recorder writes) for what is missing or unreadable."""
    if not metadata_yaml:
        return Qos()

    try:
        profiles = yaml_loader.load(metadata_yaml, "offered_qos_profiles")
    except yaml_loader.YamlError:
        return Qos()
    first = profiles[0] if isinstance(profiles, list) and profiles and isinstance(profiles[0], dict) else {}
    # rosbag2 writes words (Jazzy) or the enum numbers (older): reliability 1 reliable, 2 best
    # effort; durability 1 transient local, 2 volatile; history 1 keep last, 2 keep all.
    words = {"reliability": {1: "reliable", 2: "best_effort"}, "durability": {1: "transient_local", 2: "volatile"},
             "history": {1: "keep_last", 2: "keep_all"}}
    out = {}
    for key, names in words.items():
        value = first.get(key)
        value = names.get(value, value) if isinstance(value, int) else value
        if isinstance(value, str) and value in names.values():
            out[key] = value
    depth = first.get("depth")
    if isinstance(depth, int) and depth > 0:
        out["depth"] = depth
    return Qos(**out)


# --- the file's channels, the topic selection -------------------------------------------------

def read_channels(path) -> dict[str, ChannelInfo]:
    """{topic: ChannelInfo} of a recording: from its summary (one seek to the end) or, for a
    truncated file, from one streaming pass over its records."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")

    schemas, channels, counts = {}, {}, None
    try:
        with open(path, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise ReplayError(f"{path}: not an MCAP file")
            f.seek(0)
            summary = None
            if is_complete(path):
                summary = SeekingReader(f).get_summary()
            if summary is not None:
                schemas = dict(summary.schemas)
                channels = dict(summary.channels)
                if summary.statistics is not None:
                    counts = dict(summary.statistics.channel_message_counts)
            else:
                f.seek(0)
                try:
                    for record in checked_records(f):  # a corrupt chunk's definitions are not used
                        if isinstance(record, Schema):
                            schemas[record.id] = record
                        elif isinstance(record, Channel):
                            channels[record.id] = record
                except stream_errors():  # a truncated tail ends the listing
                    pass
    except McapError as exc:
        raise ReplayError(f"{path}: unreadable MCAP file ({exc})") from None
    out = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        name = schema.name if schema is not None else ""
        text = schema.data.decode(errors="replace") if schema is not None else ""
        out[ch.topic] = ChannelInfo(ch.topic, name, schema_is_stamped(text) if text else False,
                                    parse_qos(ch.metadata.get("offered_qos_profiles")),
                                    None if counts is None else counts.get(cid, 0))
    return out


def describe_channels(channels: dict[str, ChannelInfo]) -> str:
    """One line per recorded topic: name, type, message count."""
    return "".join(f"\n  {t} ({c.type_name}{'' if c.count is None else f', {c.count} messages'})"
                   for t, c in sorted(channels.items())) or " no topics"


def select_topics(channels: dict[str, ChannelInfo], topics: Iterable[str] | None = None,
                  clock: bool = False, path="the recording") -> list[str]:
    """The topics to replay, in the order given (default: every recorded topic, sorted; with
    `clock` the recorded /clock is left out, the replay makes its own). Raises ReplayError
    naming what the file holds for a topic it does not have."""
    if topics is None:
        chosen = sorted(t for t in channels if not (clock and t == CLOCK_TOPIC))
    else:
        chosen = list(dict.fromkeys(topics))
        missing = [t for t in chosen if t not in channels]
        if missing:
            raise ReplayError(f"{', '.join(missing)} not in {path}; it has:{describe_channels(channels)}")
        if clock and CLOCK_TOPIC in chosen:
            raise ReplayError("--clock publishes /clock from the replayed stamps: do not also replay the "
                              "recorded /clock (drop one of them)")
    if not chosen:
        raise ReplayError(f"nothing to replay: {path} has:{describe_channels(channels)}")
    return chosen


def wait_for_types(topics: Iterable[str], channels: dict[str, ChannelInfo]) -> dict[str, tuple[str, bool]]:
    """{topic: (type name, stamped)} of the topics a lockstep replay waits for: the type as
    recorded, else as in the topic contract (docs/topics.md)."""
    contract = {**TOPICS, **OPTIONAL_TOPICS}
    out = {}
    for topic in dict.fromkeys(topics):
        if not topic.startswith("/"):
            raise ReplayError(f"--wait-for {topic!r}: give an absolute topic name, e.g. /commanded_pose")
        if topic in channels and channels[topic].type_name:
            out[topic] = (channels[topic].type_name, channels[topic].stamped)
        elif topic in contract:
            out[topic] = (contract[topic], is_stamped(contract[topic]))
        else:
            raise ReplayError(f"--wait-for {topic}: its type is unknown (neither recorded nor in docs/topics.md: "
                              f"{', '.join(sorted(contract))})")
    return out


# --- reading ---------------------------------------------------------------------------------

def iter_records(path, topics: Iterable[str], channels: dict[str, ChannelInfo]) -> Iterator[Record]:
    """The recorded messages of `topics` in file order, raw (recording.reader.iter_raw_messages): a
    corrupt chunk raises CorruptChunkError, a truncated file ends at its last complete chunk
    (TruncatedRecordingWarning)."""
    stamped = {t: channels[t].stamped for t in topics if t in channels}
    for _schema, channel, msg in iter_raw_messages(path, topics, "replayed"):
        data = bytes(msg.data)
        stamp = stamp_ns(data) if stamped.get(channel.topic) and len(data) >= 12 else None
        yield Record(channel.topic, msg.publish_time, stamp, data)


# --- the two schedules -----------------------------------------------------------------------

def _check_rate(rate: float) -> float:
    rate = float(rate)
    if not rate >= 0.0 or rate == float("inf"):
        raise ReplayError(f"--rate must be a finite number >= 0 (0: as fast as possible), got {rate}")
    return rate


def timed_events(records: Iterable[Record], rate: float = 1.0, timing: str = "wall",
                 clock: bool = False) -> Iterator[Event]:
    """Every record as an Event at its recorded offset / rate (see module doc), in file order.

    timing "wall": receive time since the first record; "stamp": header stamp since the first stamp
    (unstamped records take the last stamp seen). rate 0: every offset 0. An offset earlier
    than the one before it is kept (the publisher does not wait then). clock: an Event
    /clock(t) before the first record stamped t > every earlier stamp.
    """
    rate = _check_rate(rate)
    if timing not in ("wall", "stamp"):
        raise ReplayError(f"timing must be 'wall' or 'stamp', got {timing!r}")
    t0 = None
    last_stamp = None
    clock_ns = None
    for rec in records:
        if rec.stamp_ns is not None:
            last_stamp = rec.stamp_ns
        t = rec.received_ns if timing == "wall" else last_stamp
        if t is not None and t0 is None:
            t0 = t
        offset = 0 if (rate == 0.0 or t is None) else round((t - t0) / rate)
        if clock and rec.stamp_ns is not None and (clock_ns is None or rec.stamp_ns > clock_ns):
            clock_ns = rec.stamp_ns
            yield Event(offset, CLOCK_TOPIC, clock_cdr(clock_ns))
        yield Event(offset, rec.topic, rec.data)


REORDER_STEPS = 64
"""Lockstep: a step goes out once this many later steps were seen, so a message recorded up to
64 steps late (another topic's step k+1 logged before it: a free-running graph) still joins
its step."""


def lockstep_steps(records: Iterable[Record], rate: float = 0.0, clock: bool = False,
                   stats: dict | None = None, window: int = REORDER_STEPS) -> Iterator[Step]:
    """The records grouped into Steps by stamp, in stamp order (see module doc), streaming.

    A stamped record joins the open step of its stamp (a new one if there is none), unless its
    topic is already in it (dropped: a recorded resend, counted in stats["duplicates"]); the
    smallest open step goes out once more than `window` steps are open; a record of a step
    already out is dropped (stats["late"]). An unstamped record joins the step of the stamped
    record before it in file order (the first step if none came yet). rate > 0: step k's
    offset is (t_k - t_0) / rate, else 0. clock: each step starts with /clock(t_k).
    """
    rate = _check_rate(rate)
    stats = {} if stats is None else stats
    stats.setdefault("duplicates", 0)
    stats.setdefault("late", 0)
    t0 = None
    gone: int | None = None  # stamp of the last step out
    open_steps: dict[int, tuple[set, list]] = {}
    heap: list[int] = []
    pending: list[tuple[str, bytes]] = []  # unstamped records before the first stamp
    last: int | None = None

    def pop() -> Step:
        nonlocal t0, gone
        stamp = heapq.heappop(heap)
        _, messages = open_steps.pop(stamp)
        t0 = stamp if t0 is None else t0
        gone = stamp
        offset = 0 if rate == 0.0 else round((stamp - t0) / rate)
        head = ((CLOCK_TOPIC, clock_cdr(stamp)),) if clock else ()
        return Step(stamp, offset, head + tuple(messages))

    for rec in records:
        if rec.stamp_ns is None:
            if last in open_steps:
                open_steps[last][1].append((rec.topic, rec.data))
            elif heap:
                open_steps[heap[0]][1].append((rec.topic, rec.data))
            else:
                pending.append((rec.topic, rec.data))
            continue
        if gone is not None and rec.stamp_ns <= gone:
            stats["late"] += 1
            continue
        step = open_steps.get(rec.stamp_ns)
        if step is None:
            step = open_steps[rec.stamp_ns] = (set(), pending)
            pending = []
            heapq.heappush(heap, rec.stamp_ns)
        last = rec.stamp_ns
        if rec.topic in step[0]:
            stats["duplicates"] += 1
            continue
        step[0].add(rec.topic)
        step[1].append((rec.topic, rec.data))
        while len(heap) > window:
            yield pop()
    while heap:
        yield pop()
    if pending and gone is None:
        raise ReplayError("a lockstep replay needs stamped messages: every replayed topic is unstamped")


# --- the whole plan --------------------------------------------------------------------------

@dataclasses.dataclass
class ReplayPlan:
    """Everything a replay needs, validated (`make_plan`); `schedule()` streams it."""

    path: Path
    channels: dict[str, ChannelInfo]
    topics: list[str]
    clock: bool = False
    rate: float = 1.0
    timing: str = "wall"
    wait_for: dict[str, tuple[str, bool]] = dataclasses.field(default_factory=dict)
    resend_timeout_s: float = 0.2
    max_resends: int = 25
    discovery_timeout_s: float = 10.0
    settle_s: float = 0.5
    out: Path | None = None  # MCAP of what the replay published and the --wait-for answers it received
    stats: dict = dataclasses.field(default_factory=dict)
    run_records: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    """The source's avic_run and avic_run_end metadata records (those it has), {name: {key:
    value}}: `out` carries them as they are, so it is analysed as the recorded run."""

    @property
    def lockstep(self) -> bool:
        return bool(self.wait_for)

    def publishers(self) -> dict[str, tuple[str, Qos]]:
        """{topic: (type name, recorded QoS)} of every topic the replay publishes."""
        out = {t: (self.channels[t].type_name, self.channels[t].qos) for t in self.topics}
        if self.clock:
            out[CLOCK_TOPIC] = (CLOCK_TYPE, Qos())
        return out

    def total(self) -> int | None:
        """Messages (timed) or steps (lockstep, an upper bound) to go, for the progress bar;
        None if the file has no summary."""
        counts = [self.channels[t].count for t in self.topics]
        if any(c is None for c in counts):
            return None
        return max(counts) if self.lockstep else sum(counts)

    def schedule(self) -> Iterator[Event] | Iterator[Step]:
        records = iter_records(self.path, self.topics, self.channels)
        if self.lockstep:
            return lockstep_steps(records, self.rate, self.clock, self.stats)
        return timed_events(records, self.rate, self.timing, self.clock)


def make_plan(path, topics: Iterable[str] | None = None, rate: float | None = None, clock: bool = False,
              wait_for: Iterable[str] = (), timing: str = "wall", resend_timeout_s: float = 0.2,
              max_resends: int = 25, discovery_timeout_s: float = 10.0, settle_s: float = 0.5,
              out=None) -> ReplayPlan:
    """Validate a replay's options against the file; raises ReplayError with the reason.

    rate None: 1 (timed), 0 (lockstep: as fast as the consumers answer). out: an MCAP file to
    write (not the recording itself, in an existing directory); the plan then holds the
    source's run records (run_records) for it."""
    path = Path(path)
    if out is not None:
        out = Path(out)
        if out.exists() and path.exists() and out.resolve() == path.resolve():
            raise ReplayError("--out must be another file than the recording")
        if not out.parent.is_dir():
            raise ReplayError(f"--out {out}: no directory {out.parent}")
    channels = read_channels(path)
    chosen = select_topics(channels, topics, clock, path)
    waits = wait_for_types(wait_for, channels) if wait_for else {}
    rate = _check_rate((0.0 if waits else 1.0) if rate is None else rate)
    if waits and not any(channels[t].stamped for t in chosen):
        raise ReplayError(f"--wait-for needs stamped topics to step by; {', '.join(chosen)} carry no header stamp")
    if timing not in ("wall", "stamp"):
        raise ReplayError(f"timing must be 'wall' or 'stamp', got {timing!r}")
    for name, value in (("--resend-timeout", resend_timeout_s), ("--discovery-timeout", discovery_timeout_s)):
        if not value > 0:
            raise ReplayError(f"{name} must be > 0, got {value}")
    if not settle_s >= 0 or max_resends < 0:
        raise ReplayError("--settle and --max-resends must be >= 0")
    records = {}
    if out is not None:
        metadata = read_metadata(path)
        records = {name: metadata[name] for name in (RUN_METADATA, RUN_END_METADATA) if name in metadata}
    return ReplayPlan(path, channels, chosen, clock, rate, timing, waits, float(resend_timeout_s),
                      int(max_resends), float(discovery_timeout_s), float(settle_s), out, run_records=records)


__all__ = ["CLOCK_TOPIC", "ChannelInfo", "Event", "Qos", "Record", "ReplayError", "ReplayPlan", "Step",
           "clock_cdr", "describe_channels", "iter_records", "lockstep_steps", "make_plan",
           "parse_qos", "read_channels", "select_topics", "stamp_ns", "timed_events", "wait_for_types"]
