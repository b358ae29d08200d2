"""MCAP recordings (avic_sim/recording/): schemas, batch runs as the ROS graph's topics, exact
replay of the metrics, the fast analysis reader, kill -9 crash safety and recovery. No ROS
processes: the batch simulator writes the files, a plain subprocess plays the killed recorder.
"""
import json
import os
import random
import select
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap_damage import with_strays

from avic_control.scenario import build_arm, load_scenario
from avic_ros.topics import FRAMES, TOPICS
from avic_sim import cli
from avic_sim.metrics import compute_metrics
from avic_sim.recording.batch import write_run_mcap
from avic_sim.recording.metadata import run_metadata, scenario_from_metadata
from avic_sim.recording.reader import TruncatedRecordingWarning, is_complete, iter_messages, read_metadata
from avic_sim.recording.recover import recover
from avic_sim.recording.schemas import _dependencies, cdr_encoder, message_definition
from avic_sim.recording.series import run_log_from_mcap, series_from_mcap
from avic_sim.recording.writer import McapRunWriter
from avic_sim.report import write_run
from avic_sim.simulator import metrics_context, run, run_metrics

REPO = Path(__file__).resolve().parents[1]
# 0.6 s, not less: the metrics after skip_s = 0.5 s (rms errors, contact lost) would all be NaN
# in a shorter run, and "equal" would not test them.
DURATION = 0.6


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A short batch run written by `avic sim --out`'s write_run: metrics.json, figures, run.mcap."""
    out = tmp_path_factory.mktemp("batch")
    log = run(load_scenario("flat"), duration=DURATION, progress=False)
    metrics = run_metrics(log)
    write_run(log, metrics, out)
    return log, metrics, out, out / "run.mcap"


def _json_text(obj) -> str:
    return json.dumps(obj, sort_keys=True)  # NaN-safe equality of metrics


# --- schemas ---------------------------------------------------------------------------------

def test_wrench_stamped_definition_is_rosbag2s_concatenation():
    text = message_definition("geometry_msgs/msg/WrenchStamped")
    sections = text.split("\n" + "=" * 80 + "\n")
    assert "std_msgs/Header header" in sections[0] and "Wrench wrench" in sections[0]
    names = [s.splitlines()[0] for s in sections[1:]]
    # each dependency once, depth first, sorted as rosbag2's std::set
    assert names == ["MSG: geometry_msgs/Wrench", "MSG: geometry_msgs/Vector3", "MSG: std_msgs/Header",
                     "MSG: builtin_interfaces/Time"]
    assert "float64 x" in sections[2] and "string frame_id" in sections[3] and "uint32 nanosec" in sections[4]
    assert message_definition("geometry_msgs/WrenchStamped") == text  # short name too


def test_dependency_resolution():
    deps = _dependencies("Header header  # comment\nPoint[] points\nstring<=8 name\nuint8 A=1\n"
                         "builtin_interfaces/Time[3] t\n# Foo foo\n", "geometry_msgs")
    assert deps == {"std_msgs/Header", "geometry_msgs/Point", "builtin_interfaces/Time"}


@pytest.mark.parametrize("type_name", sorted(set(TOPICS.values()) | {"diagnostic_msgs/msg/DiagnosticArray"}))
def test_every_recorded_type_has_a_schema_mcap_ros2_parses(type_name):
    assert cdr_encoder(type_name) is not None
    if type_name == "diagnostic_msgs/msg/DiagnosticArray":
        text = message_definition(type_name)
        assert "MSG: diagnostic_msgs/DiagnosticStatus" in text and "MSG: diagnostic_msgs/KeyValue" in text


# --- batch runs as MCAP ----------------------------------------------------------------------

def test_batch_mcap_decodes_with_mcap_ros2(batch):
    from mcap.reader import SeekingReader
    from mcap_ros2.decoder import DecoderFactory

    log, _, _, path = batch
    n = len(log.t)
    counts, frames = {}, {}
    with open(path, "rb") as f:
        reader = SeekingReader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == n * len(TOPICS)
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == TOPICS
        for c in summary.channels.values():
            assert c.message_encoding == "cdr" and summary.schemas[c.schema_id].encoding == "ros2msg"
            qos = yaml.safe_load(c.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable" and qos[0]["history"] == "keep_last"
        for schema, channel, msg, dec in reader.iter_decoded_messages(log_time_order=False):
            k = counts.get(channel.topic, 0)
            counts[channel.topic] = k + 1
            assert msg.sequence == k and msg.log_time == msg.publish_time == round(log.t[k] * 1e9)
            # the vectorised CDR is what mcap_ros2 encodes from the schema, byte for byte
            assert cdr_encoder(schema.name)(dec) == msg.data
            if hasattr(dec, "header"):
                frames[channel.topic] = dec.header.frame_id
                assert dec.header.stamp.sec * 10**9 + dec.header.stamp.nanosec == msg.log_time
            if channel.topic == "/wrench":
                assert [dec.wrench.force.x, dec.wrench.force.y] == log.wrench[k, :2].tolist()
            elif channel.topic == "/joint_states":
                assert list(dec.position) == log.q[k].tolist() and list(dec.name) == ["joint1", "joint2", "joint3"]
            elif channel.topic == "/impedance_controller/mode":
                assert dec.data == log.mode[k]
            elif channel.topic == "/clock":
                assert dec.clock.sec * 10**9 + dec.clock.nanosec == msg.log_time
    assert counts == {topic: n for topic in TOPICS}
    assert frames == {t: FRAMES.get(t, "base_link") for t in TOPICS if t not in
                      ("/clock", "/impedance_controller/mode", "/ik_resolver/manipulability")}


def test_batch_mcap_decodes_with_rosbags(batch):
    from rosbags.highlevel import AnyReader

    log, _, _, path = batch
    n = len(log.t)
    with AnyReader([path]) as reader:
        assert {c.topic: (c.msgtype, c.msgcount) for c in reader.connections} == \
            {topic: (type_name, n) for topic, type_name in TOPICS.items()}
        seen = {}
        for conn, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            k = seen.get(conn.topic, 0)
            seen[conn.topic] = k + 1
            assert timestamp == round(log.t[k] * 1e9)
            if conn.topic == "/ft_sensor/raw":
                assert msg.header.frame_id == "ft_sensor"
                assert [msg.wrench.force.x, msg.wrench.torque.z] == [log.raw_wrench[k, 0], log.raw_wrench[k, 5]]
            elif conn.topic == "/ik_resolver/manipulability":
                assert msg.data > 0
    assert seen == {topic: n for topic in TOPICS}


def test_iter_messages_streams_every_message_decoded(batch):
    log, _, _, path = batch
    msgs = list(iter_messages(path, topics=["/impedance_controller/psi"]))
    assert len(msgs) == len(log.t)
    assert np.array_equal([[m.message.vector.x, m.message.vector.y] for m in msgs], log.psi)
    assert sum(1 for _ in iter_messages(path)) == len(log.t) * len(TOPICS)


def test_metadata_rebuilds_the_scenario(batch):
    log, _, _, path = batch
    s = series_from_mcap(path)
    run_md = s["run"]
    assert run_md["scenario"] == "flat" and run_md["controller"] == "avic" and run_md["ik"] == "dls"
    assert run_md["source"] == "batch" and run_md["git_commit"] and run_md["start_time"][:2] == "20"
    assert run_md["wall_time_s"] == log.wall_time_s
    assert run_md["nodes"]["avic_sim.simulator"]["scenario"] == "flat"
    sc = scenario_from_metadata(run_md)
    assert sc.name == "flat" and sc.raw == log.scenario.raw


# --- exact replay ----------------------------------------------------------------------------

def test_series_from_mcap_equals_the_run_log(batch):
    log, _, _, path = batch
    s = series_from_mcap(path)
    for key in ("t", "q", "qd", "effort", "q_cmd", "x_c", "wrench", "raw_wrench", "f_d", "psi"):
        assert np.array_equal(s[key], getattr(log, key)), key
    assert s["mode"].tolist() == log.mode.tolist()
    assert s["counts"] == {topic: len(log.t) for topic in TOPICS} and not s["truncated"]


def test_metrics_from_the_recording_equal_the_batchs_exactly(batch):
    log, metrics, _, path = batch
    s = series_from_mcap(path)
    sc = scenario_from_metadata(s["run"])
    x, w = build_arm(sc).tool_kinematics(s["q"])
    assert np.array_equal(x, log.x) and np.array_equal(w, log.manipulability)
    direct = compute_metrics(s["t"], s["wrench"], s["f_d"], x, w, metrics_context(sc))
    assert _json_text(direct) == _json_text(
        compute_metrics(log.t, log.wrench, log.f_d, log.x, log.manipulability, metrics_context(log.scenario)))
    assert _json_text(run_metrics(run_log_from_mcap(path))) == _json_text(metrics)
    assert np.isfinite(metrics["force"]["rms_error_N"])  # the run is long enough to test it


def test_tool_kinematics_equals_the_arm_row_by_row():
    arm = build_arm(load_scenario("flat"))
    q = np.random.default_rng(7).uniform(-2.8, 2.8, (2000, arm.n))
    x, w = arm.tool_kinematics(q)
    assert np.array_equal(x, [arm.fk(r) for r in q]) and np.array_equal(w, [arm.manipulability(r) for r in q])


def test_fast_reader_without_message_index_other_frames_and_republished_steps(tmp_path):
    """The fallbacks of series_from_mcap: chunks without message index (walked), a frame_id the
    fixed layout does not expect (decoded one by one), a stamp sent twice with other values (the
    first kept, the loop's; the second stray)."""
    from mcap.writer import IndexType, Writer

    path = tmp_path / "variants.mcap"
    types = {t: TOPICS[t] for t in ("/wrench", "/joint_states", "/impedance_controller/mode")}
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=4096, index_types=IndexType.ALL & ~IndexType.MESSAGE)
        writer.start(profile="ros2")
        ids = {}
        for topic, type_name in types.items():
            sid = writer.register_schema(type_name, "ros2msg", message_definition(type_name).encode())
            ids[topic] = writer.register_channel(topic, "cdr", sid)
        writer.add_metadata("avic_run", run_metadata(load_scenario("flat"), "avic", "dls"))
        expected = []
        steps = list(range(300)) + [150]  # step 150 sent again with other values
        for i, k in enumerate(steps):
            ns = k * 1_000_000
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            fx = float(i)
            frame = "base_link" if k % 7 else "elsewhere"
            w = {"header": {"stamp": stamp, "frame_id": frame}, "wrench": {"force": {"x": fx}}}
            js = {"header": {"stamp": stamp, "frame_id": "base_link"}, "name": ["j1", "j2"],
                  "position": [fx, -fx], "velocity": [0.0, 0.0], "effort": [1.0, 2.0]}
            for topic, msg in (("/wrench", w), ("/joint_states", js),
                               ("/impedance_controller/mode", {"data": "hold" if k % 2 else "contact"})):
                writer.add_message(ids[topic], ns, cdr_encoder(types[topic])(msg), ns)
            expected.append((k, fx))
        writer.finish()
    s = series_from_mcap(path)
    first = dict(expected[:300])  # each step's first values
    assert s["stamp_ns"].tolist() == [k * 1_000_000 for k in range(300)]
    assert s["wrench"][:, 0].tolist() == [first[k] for k in range(300)]
    assert s["q"][:, 1].tolist() == [-first[k] for k in range(300)]
    assert {t: v.tolist() for t, v in s["stray"].items()} == {"/wrench": [150_000_000], "/joint_states": [150_000_000]}
    assert s["effort"][0].tolist() == [1.0, 2.0]
    assert s["counts"] == {t: len(steps) for t in types}
    assert s["mode"][:3].tolist() == ["contact", "hold", "contact"]


# --- crash safety ----------------------------------------------------------------------------

WRITER_CHILD = textwrap.dedent("""
    import mmap, struct, sys, time
    from avic_ros.topics import TOPICS
    from avic_sim.recording.metadata import run_metadata
    from avic_sim.recording.schemas import cdr_encoder
    from avic_sim.recording.writer import McapRunWriter

    path, progress = sys.argv[1], sys.argv[2]
    enc = {t: cdr_encoder(ty) for t, ty in TOPICS.items()}

    def message(topic, ns):
        st = {"sec": ns // 10**9, "nanosec": ns % 10**9}
        h = {"stamp": st, "frame_id": "base_link"}
        x = ns * 1e-9
        if topic == "/clock":
            return {"clock": st}
        if topic in ("/joint_states", "/joint_command"):
            return {"header": h, "name": ["joint1", "joint2", "joint3"], "position": [x, 2 * x, 3 * x],
                    "velocity": [1.0, 2.0, 3.0], "effort": [0.1, 0.2, 0.3]}
        if topic == "/commanded_pose":
            return {"header": h, "pose": {"position": {"x": x}, "orientation": {"w": 1.0}}}
        if topic in ("/impedance_controller/force_error", "/impedance_controller/psi"):
            return {"header": h, "vector": {"x": x}}
        if topic == "/ik_resolver/manipulability":
            return {"data": x}
        return {"header": h, "wrench": {"force": {"x": -20.0 - x}}}

    writer = McapRunWriter(path, metadata=run_metadata("flat", "avic", "dls", source="test"))
    for topic, type_name in TOPICS.items():
        writer.add_channel(topic, type_name)
    f = open(progress, "r+b")
    done = mmap.mmap(f.fileno(), 8)
    start, k, ready = time.monotonic(), 0, False
    while k < 60_000:  # 60 s: never reached, the test kills this process
        ns = k * 1_000_000
        for topic in TOPICS:
            if topic == "/impedance_controller/mode":
                writer.write_message(topic, {"data": "contact"}, ns)  # mcap_ros2's encoder
            else:
                writer.write_serialized(topic, enc[topic](message(topic, ns)), ns)  # as the recorder
        done[:8] = struct.pack("<q", ns)  # every message of step k is written
        if not ready and ns >= 1_000_000_000:
            print("ready", flush=True)
            ready = True
        k += 1
        delay = start + k * 1e-3 - time.monotonic()  # 1 kHz, paced to the wall clock
        if delay > 0:
            time.sleep(delay)
""")


def _raw_messages(path, complete: bool):
    from mcap.reader import NonSeekingReader, SeekingReader

    out = []
    with open(path, "rb") as f:
        reader = SeekingReader(f) if complete else NonSeekingReader(f, validate_crcs=True)
        it = reader.iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, msg = next(it)
            except StopIteration:
                break
            except Exception:  # the truncation
                assert not complete
                break
            out.append((channel.topic, schema.name, schema.data, dict(channel.metadata), msg.log_time,
                        msg.publish_time, msg.sequence, msg.data))
    return out


def test_kill_9_loses_at_most_100_ms_and_recover_completes_the_file(tmp_path):
    path, progress, child = tmp_path / "killed.mcap", tmp_path / "progress", tmp_path / "child.py"
    progress.write_bytes(b"\0" * 8)
    child.write_text(WRITER_CHILD)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, str(child), str(path), str(progress)], stdout=subprocess.PIPE,
                            cwd=REPO, env=env)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready and proc.stdout.readline().strip() == b"ready", "the writer did not start"
        time.sleep(random.uniform(0.0, 0.15))  # anywhere in a chunk's life
        os.kill(proc.pid, signal.SIGKILL)  # this test's own child only
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    with open(progress, "rb") as f:
        (written_ns,) = struct.unpack("<q", f.read(8))
    assert written_ns >= 1_000_000_000
    assert path.stat().st_size > 0 and not is_complete(path)

    # Readable with the non-seeking reader up to its last complete chunk.
    broken = _raw_messages(path, complete=False)
    last_ns = max(m[4] for m in broken)
    loss_s = (written_ns - last_ns) / 1e9
    print(f"\nkill -9 after {written_ns / 1e9:.3f} s of log time: file {path.stat().st_size} B, "
          f"{len(broken)} messages up to {last_ns / 1e9:.3f} s, lost {loss_s * 1e3:.1f} ms")
    assert loss_s <= 0.101  # one chunk spans < 100 ms of log time; +1 step for a chunk closed mid-step
    per_topic = {}
    for topic, *_, seq, _ in broken:
        assert seq == per_topic.get(topic, 0)  # no gap in any topic
        per_topic[topic] = seq + 1
    with pytest.warns(TruncatedRecordingWarning):
        assert sum(1 for _ in iter_messages(path)) == len(broken)
    fast = series_from_mcap(path)
    assert fast["truncated"] and len(fast["t"]) == per_topic["/wrench"]

    # recover: a complete, indexed file with the same schemas, channels, metadata and messages.
    fixed = tmp_path / "fixed.mcap"
    counts = recover(path, fixed)
    assert counts["truncated"] and counts["messages"] == len(broken) and counts["topics"] == per_topic
    assert is_complete(fixed)
    from mcap.reader import SeekingReader

    with open(fixed, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    assert summary.statistics.message_count == len(broken)
    assert _raw_messages(fixed, complete=True) == broken
    assert read_metadata(fixed) == read_metadata(path) and read_metadata(fixed)["avic_run"]["scenario"] == "flat"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete file: no truncation warning
        assert sum(1 for _ in iter_messages(fixed)) == len(broken)


def test_recover_of_a_complete_file_is_a_copy(batch, tmp_path):
    _, _, _, path = batch
    counts = recover(path, tmp_path / "copy.mcap")
    assert not counts["truncated"]
    assert _raw_messages(tmp_path / "copy.mcap", complete=True) == _raw_messages(path, complete=True)


def test_writer_flushes_by_log_time_and_counts_sequences(tmp_path):
    path = tmp_path / "w.mcap"
    with McapRunWriter(path, flush_wall_s=None) as w:
        w.add_channel("/ik_resolver/manipulability", "std_msgs/msg/Float64")
        for k in range(1000):  # 1 s at 1 kHz
            w.write_message("/ik_resolver/manipulability", {"data": float(k)}, k * 1_000_000)
        assert w.chunks_flushed == 9  # a chunk each 100 ms of log time; the 10th closes with the file
    msgs = list(iter_messages(path))
    assert [m.message.data for m in msgs] == [float(k) for k in range(1000)]
    assert [m.sequence for m in msgs] == list(range(1000))


# --- the composed recorder's feed ------------------------------------------------------------

def _feed_writer(path, **options):
    writer = McapRunWriter(path, **options)
    writer.add_channel("/ik_resolver/manipulability", "std_msgs/msg/Float64")
    return writer


def _float64(topic, value) -> bytes:
    return cdr_encoder("std_msgs/msg/Float64")({"data": value})


def test_a_feed_writes_in_order_off_the_offering_thread_and_counts_what_its_full_queue_refused(tmp_path):
    """MessageFeed: offer() only queues (nothing encoded on the offering thread); past `limit`
    waiting, a message is not taken but counted per topic; the thread writes the rest in order."""
    import threading

    from avic_sim.recording.feed import MessageFeed

    writes, threads = [], set()

    def encode(topic, value):
        threads.add(threading.get_ident())
        return _float64(topic, value)

    feed = MessageFeed({"/a", "/b"}, encode, lambda topic, data, ns: writes.append((topic, data, ns)), limit=5)
    for k in range(7):
        feed.offer("/a" if k % 2 == 0 else "/b", float(k), k)
    assert not writes and not threads and feed.overflow == {"/a": 1, "/b": 1}   # 5 taken, 5 and 6 not
    feed.start()
    feed.close(timeout_s=30)
    assert [(t, ns) for t, _, ns in writes] == [("/a", 0), ("/b", 1), ("/a", 2), ("/b", 3), ("/a", 4)]
    assert writes[3][1] == _float64("/b", 3.0)
    assert threads and threading.get_ident() not in threads
    feed.offer("/a", 9.0, 9)   # closed: nothing more taken
    assert len(writes) == 5


def test_a_feed_counts_what_its_writer_refused_as_overflow(tmp_path, monkeypatch):
    """A write that returns False (PipedRunWriter with its buffer full) is a message not recorded:
    counted per topic in `overflow` with the queue's own, the rest written in order."""
    from avic_sim.recording import piped
    from avic_sim.recording.feed import MessageFeed
    from avic_sim.recording.piped import FRAME, PipedRunWriter

    monkeypatch.setattr(piped, "SEND_S", 3600.0)   # the buffer handed over only by idle(): never here

    data = _float64("/a", 0.0)
    writer = PipedRunWriter(tmp_path / "refused.mcap", compression="none", limit=4096)
    writer.add_channel("/a", "std_msgs/msg/Float64")
    writer.add_channel("/b", "std_msgs/msg/Float64")
    room = (4096 - len(writer._buffer)) // (FRAME.size + len(data))
    feed = MessageFeed({"/a", "/b"}, _float64, writer.write_serialized, limit=room + 10)
    for k in range(room + 14):    # no idle(): nothing leaves the writer's buffer while they come
        feed.offer("/a" if k % 2 == 0 else "/b", float(k), k)
    feed.close()                  # never started: written here
    assert feed.overflow == {"/a": 7, "/b": 7}   # 10 refused by the writer, 4 by the queue
    writer.close()
    assert [m.message.data for m in iter_messages(tmp_path / "refused.mcap")] == [float(k) for k in range(room)]


def test_a_feed_with_hold_at_keeps_its_publisher_waiting_while_that_many_are_queued():
    """hold_at (a lockstep run: no deadline): offer() waits while hold_at messages are queued, so
    the queue, and what a kill would lose, never holds more; every message is written, in order."""
    from avic_sim.recording.feed import MessageFeed

    queued, written = [], []
    feed = None

    def write(topic, data, ns):
        queued.append(len(feed._queue))
        written.append(ns)
        time.sleep(0.001)   # a writer slower than its publisher

    feed = MessageFeed({"/a"}, lambda topic, msg: b"", write, hold_at=10)
    feed.start()
    for k in range(200):
        feed.offer("/a", None, k)
    feed.close(timeout_s=60)
    assert written == list(range(200)) and not feed.overflow
    assert max(queued) <= 10, max(queued)


def test_a_feed_writes_as_soon_as_a_wake_on_message_is_queued():
    """wake_on (the step's command): the thread, waiting for drain_s (here an hour), writes what
    is queued once such a message comes."""
    from avic_sim.recording.feed import MessageFeed

    written, started = [], []
    feed = MessageFeed({"/a", "/cmd"}, lambda topic, msg: b"", lambda topic, data, ns: written.append(topic),
                       drain_s=3600, wake_on={"/cmd"}, on_start=lambda: started.append(True))
    feed.start()
    deadline = time.monotonic() + 60
    for k in range(3):
        feed.offer("/a", None, 2 * k)
        feed.offer("/cmd", None, 2 * k + 1)
        while len(written) < 2 * k + 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert written == ["/a", "/cmd"] * 3 and started == [True]
    feed.close(timeout_s=30)


def test_a_pumped_feed_writes_on_the_pumping_thread_and_on_its_own_only_once_the_pumps_stop():
    """pump() (the chain's observers' slot): what is queued is written on the pumping thread, in
    order; while pumps come the feed's thread writes nothing (one thread of the chain in Python at
    a time); a pump that finds the thread writing returns at once; once no pump came for drain_s
    the thread writes what is queued."""
    import threading

    from avic_sim.recording.feed import MessageFeed

    written = []
    feed = MessageFeed({"/a"}, lambda topic, msg: b"",
                       lambda topic, data, ns: written.append((ns, threading.get_ident())), drain_s=2.0)
    feed.pump()          # before the thread starts: it finds the pumps on
    feed.start()
    me = threading.get_ident()
    for k in range(50):
        feed.offer("/a", None, k)
        feed.pump()
    assert written == [(k, me) for k in range(50)]
    with feed._writing:  # the thread writing: a pump leaves the queue to it
        feed.offer("/a", None, 50)
        feed.pump()
        assert len(written) == 50
    feed.offer("/a", None, 51)   # no pump from now on
    deadline = time.monotonic() + 60
    while len(written) < 52 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [ns for ns, _ in written] == list(range(52))
    assert {ident for _, ident in written[50:]} == {feed._thread.ident}
    feed.close(timeout_s=30)


def _disk_full(room, real_write):
    """A DirectFile.write that fails with ENOSPC once `room` bytes are written (a full disk),
    having written what fits, as a disk that fills mid-write does."""
    import errno

    def write(file, data):
        size = memoryview(data).nbytes
        if file.tell() + size > room:
            if room > file.tell():
                real_write(file, memoryview(data)[:room - file.tell()])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(file, data)

    return write


def test_a_feed_whose_disk_fills_stops_once_and_leaves_a_file_avic_recover_completes(tmp_path, monkeypatch, capsys):
    """A write that fails mid-run (ENOSPC): on_error once with it, nothing more taken or written;
    the writer abandoned, the file as far as it got is read by `avic recover` (and then analysed
    as any recording)."""
    import errno

    from avic_sim.recording import writer as writer_module
    from avic_sim.recording.feed import MessageFeed

    monkeypatch.setattr(writer_module.DirectFile, "write", _disk_full(40_000, writer_module.DirectFile.write))
    path = tmp_path / "full.mcap"
    writer = _feed_writer(path, flush_wall_s=None, compression="none")
    errors = []
    feed = MessageFeed({"/ik_resolver/manipulability"}, _float64,
                       lambda topic, data, ns: writer.write_serialized(topic, data, ns), on_error=errors.append)
    for k in range(5000):   # 5 s at 1 kHz: far more than 40 kB
        feed.offer("/ik_resolver/manipulability", float(k), k * 1_000_000)
    feed.start()
    feed.close(timeout_s=60)
    assert len(errors) == 1 and errors[0].errno == errno.ENOSPC
    written = writer.message_count
    assert 0 < written < 5000
    feed.offer("/ik_resolver/manipulability", 1.0, 10**10)   # no more taken
    writer.abandon()
    assert path.stat().st_size == 40_000 and not is_complete(path)
    monkeypatch.undo()
    assert cli.main(["recover", str(path), str(tmp_path / "fixed.mcap")]) == 0
    values = [m.message.data for m in iter_messages(tmp_path / "fixed.mcap")]
    assert values == [float(k) for k in range(len(values))] and 0 < len(values) <= written


def test_a_composed_recorders_file_holds_all_but_its_last_50_ms_at_any_time(tmp_path):
    """The composed recorder's writer (recorder.COMPOSED_FLUSH_NS) fed as in the chain: whatever
    the moment of a SIGKILL, the file on disk holds every message up to COMPOSED_FLUSH_NS (50 ms)
    of log time before the newest written; the feed's drain adds DRAIN_S (10 ms): under 100 ms
    lost. Then, with nothing more coming, the idle flush puts the rest on disk."""
    import shutil

    from avic_sim.nodes.recorder import COMPOSED_FLUSH_NS
    from avic_sim.recording.feed import DRAIN_S, MessageFeed

    assert COMPOSED_FLUSH_NS + DRAIN_S * 1e9 < 100_000_000
    path = tmp_path / "live.mcap"
    writer = _feed_writer(path, flush_period_ns=COMPOSED_FLUSH_NS, flush_wall_s=None)
    copies = []

    def write(topic, data, ns):
        writer.write_serialized(topic, data, ns)
        if ns % 37_000_000 == 0:   # now and then, the file as a SIGKILL would leave it
            copy = tmp_path / f"killed-{len(copies)}.mcap"
            shutil.copyfile(path, copy)
            copies.append((copy, ns))

    feed = MessageFeed({"/ik_resolver/manipulability"}, _float64, write)
    for k in range(2000):
        feed.offer("/ik_resolver/manipulability", float(k), k * 1_000_000)
    feed.start()
    feed.close(timeout_s=60)
    assert len(copies) >= 50
    for copy, newest in copies:
        on_disk = [m[4] for m in _raw_messages(copy, complete=False)]
        assert (max(on_disk) if on_disk else -1) >= newest - COMPOSED_FLUSH_NS, (copy, newest)
    waiting = tmp_path / "idle.mcap"
    writer = _feed_writer(waiting, flush_period_ns=COMPOSED_FLUSH_NS, flush_wall_s=COMPOSED_FLUSH_NS / 1e9)
    feed = MessageFeed({"/ik_resolver/manipulability"}, _float64, writer.write_serialized, idle=writer.flush_if_due)
    feed.start()
    feed.offer("/ik_resolver/manipulability", 1.0, 5)
    deadline = time.monotonic() + 60
    while not _raw_messages(waiting, complete=False) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [m[4] for m in _raw_messages(waiting, complete=False)] == [5]   # on disk, the file still open
    feed.close(timeout_s=30)
    writer.close()


def test_analyze_says_when_the_recorders_queue_was_full(batch, tmp_path, capnotes):
    log = batch[0]
    path = tmp_path / "overflow.mcap"
    write_run_mcap(log, path, metadata={"queue_overflow": json.dumps({"/joint_states": 3, "/wrench": 0})})
    assert cli.main(["analyze", str(path), "--json"]) == 3
    out, err = capnotes.readouterr()
    recording = json.loads(out)["recording"]
    assert not recording["complete"] and recording["queue_overflow"] == {"/joint_states": 3}
    assert err == f"avic analyze: {path}: the recorder's queue was full: 3 messages not recorded (/joint_states 3)\n"


# --- the CLI -----------------------------------------------------------------------------------

def test_avic_analyze_json_equals_metrics_json_and_plots(batch, tmp_path, capnotes):
    _, _, out, path = batch
    assert cli.main(["analyze", str(path), "--json"]) == 0
    printed = json.loads(capnotes.readouterr().out)
    recording = printed.pop("recording")
    assert _json_text(printed) == _json_text(json.loads((out / "metrics.json").read_text()))
    assert recording["complete"] and recording["notes"] == [] and recording["steps"] == round(DURATION * 1000) + 1
    assert recording["end_s"] == recording["expected_end_s"] == DURATION

    plots = tmp_path / "plots"
    assert cli.main(["analyze", str(path), "--plot", str(plots), "--compare", str(path)]) == 0
    capnotes.readouterr()
    for name in ("force.png", "force_error.png", "position.png", "manipulability.png", "psi.png", "fig7_flat_avic.png",
                 "fig2_schematic.png", "compare_tracking.png", "compare/force.png", "report.md", "metrics.json"):
        assert (plots / name).is_file() and (plots / name).stat().st_size > 0, name
    assert not (plots / "tracking.png").exists() and not (plots / "compare_force_error.png").exists()
    report = (plots / "report.md").read_text()
    assert "| force.rms_error_N |" in report and "![" in report and "difference" in report
    assert "(complete, " in report


def test_avic_recover_cli(batch, tmp_path, capnotes):
    _, _, _, path = batch
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert cli.main(["recover", str(cut), str(tmp_path / "ok.mcap"), "--json"]) == 0
    counts = json.loads(capnotes.readouterr().out)
    assert counts["truncated"] and 0 < counts["messages"] < len(TOPICS) * DURATION * 1000
    assert is_complete(tmp_path / "ok.mcap")


# --- never lose a file: recover's output, analyze's input ------------------------------------

def test_recover_never_overwrites_and_leaves_nothing_when_it_fails(batch, tmp_path, capnotes, monkeypatch):
    _, _, _, path = batch
    precious = tmp_path / "precious.mcap"
    precious.write_bytes(b"precious")

    def files():
        return sorted(p.name for p in tmp_path.iterdir())

    assert cli.main(["recover", str(tmp_path / "nonexistent.mcap"), str(precious)]) == 2
    assert capnotes.readouterr().err == f"avic recover: error: {tmp_path / 'nonexistent.mcap'}: no such file\n"
    assert precious.read_bytes() == b"precious" and files() == ["precious.mcap"]

    assert cli.main(["recover", str(path), str(precious)]) == 2  # an existing output: refused
    assert capnotes.readouterr().err == f"avic recover: error: {precious} exists; --force overwrites it\n"
    assert precious.read_bytes() == b"precious" and files() == ["precious.mcap"]

    (tmp_path / "text.mcap").write_text("not a recording\n")
    assert cli.main(["recover", str(tmp_path / "text.mcap"), str(tmp_path / "out.mcap")]) == 2
    assert "not an MCAP file" in capnotes.readouterr().err and files() == ["precious.mcap", "text.mcap"]

    from mcap.writer import Writer

    def full_disk(self):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:  # a failure after most of the file was written
        m.setattr(Writer, "finish", full_disk)
        with pytest.raises(OSError, match="No space left"):
            recover(path, precious, overwrite=True)
    assert precious.read_bytes() == b"precious" and files() == ["precious.mcap", "text.mcap"]

    assert cli.main(["recover", str(path), str(precious), "--force"]) == 0
    capnotes.readouterr()
    assert is_complete(precious) and _raw_messages(precious, complete=True) == _raw_messages(path, complete=True)
    assert files() == ["precious.mcap", "text.mcap"]


def test_analyze_a_missing_file_a_directory_or_not_mcap_one_line_exit_2(batch, tmp_path, capnotes):
    _, _, out, _ = batch
    (tmp_path / "text.mcap").write_text("not a recording\n")
    for arg, reason in ((tmp_path / "missing.mcap", f"{tmp_path / 'missing.mcap'}: no such file"),
                        (tmp_path, f"{tmp_path} is a directory, not an MCAP file"),
                        (out, f"{out} is a directory, not an MCAP file (the run's recording is {out / 'run.mcap'})"),
                        (tmp_path / "text.mcap", "not an MCAP file (it does not start with the MCAP magic)")):
        assert cli.main(["analyze", str(arg)]) == 2, arg
        err = capnotes.readouterr().err
        assert err.startswith("avic analyze: error: ") and err.endswith(reason + "\n") and err.count("\n") == 1


# --- corrupt chunks --------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["zstd", "none"])
def damaged(request, batch, tmp_path_factory):
    """The batch run written with `compression`, and a copy with 8 bytes inverted inside the
    chunk of 0.3-0.4 s. Uncompressed, the bad bytes still parse: only the CRC shows them."""
    from mcap_damage import chunk_indexes, corrupt_chunk

    log = batch[0]
    out = tmp_path_factory.mktemp(f"damaged-{request.param}")
    good = out / "good.mcap"
    write_run_mcap(log, good, compression=request.param)
    k = next(i for i, c in enumerate(chunk_indexes(good)) if c.message_start_time == 300_000_000)
    index = corrupt_chunk(good, out / "bad.mcap", k)
    return log, good, out / "bad.mcap", index, k


def test_the_damage_is_real_mcaps_reader_rejects_it(damaged):
    from mcap.reader import make_reader
    from mcap.stream_reader import CRCValidationError

    _, good, bad, _, _ = damaged
    with open(good, "rb") as f:
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == 601 * len(TOPICS)
    with open(bad, "rb") as f, pytest.raises(CRCValidationError):
        for _ in make_reader(f, validate_crcs=True).iter_messages():
            pass


def test_every_reader_stops_at_a_corrupt_chunk_and_names_it(damaged):
    from avic_sim.recording.reader import CorruptChunkError

    log, good, bad, index, _ = damaged
    with pytest.raises(CorruptChunkError) as caught:
        for _ in iter_messages(bad):
            pass
    chunk = caught.value.chunk
    assert (chunk.offset, chunk.start_ns, chunk.end_ns) == (index.chunk_start_offset, 300_000_000, 400_000_000)
    assert f"corrupt chunk at byte {index.chunk_start_offset} (log time 0.300-0.400 s" in str(caught.value)

    s = series_from_mcap(bad)  # the fast reader: the series stop before the chunk, exact up to it
    assert s["corrupt"].offset == index.chunk_start_offset and "CRC mismatch" in s["corrupt"].reason
    n = len(s["t"])
    assert s["t"][-1] == 0.299 and n == 300
    for key in ("wrench", "f_d", "q", "psi"):
        assert np.array_equal(s[key], getattr(log, key)[:n]), key
    assert read_metadata(bad) == read_metadata(good)


def test_analyze_stops_at_a_corrupt_chunk_and_says_so(damaged, capnotes):
    _, _, bad, index, _ = damaged
    assert cli.main(["analyze", str(bad), "--json"]) == 3
    out, err = capnotes.readouterr()
    recording = json.loads(out)["recording"]
    assert not recording["complete"] and recording["corrupt_chunk"]["offset"] == index.chunk_start_offset
    assert recording["end_s"] == 0.299 and recording["expected_end_s"] == DURATION
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"avic analyze: {bad}: corrupt chunk at byte "
                                                   f"{index.chunk_start_offset} (log time 0.300-0.400 s")
    assert "analysed up to it (0.299 s of 0.600 s)" in lines[0]


def test_recover_drops_a_corrupt_chunk_and_keeps_every_valid_one_after_it(damaged, tmp_path, capnotes):
    _, good, bad, index, _ = damaged
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(bad), str(fixed), "--json"]) == 0
    counts = json.loads(capnotes.readouterr().out)
    dropped = counts["dropped"]
    assert not counts["truncated"] and dropped["chunks"] == 1
    assert dropped["log_time_ns"] == [300_000_000, 400_000_000]
    assert dropped["corrupt_chunks"][0]["offset"] == index.chunk_start_offset
    before = _raw_messages(good, complete=True)
    after = _raw_messages(fixed, complete=True)
    kept = [m for m in before if m[4] < 300_000_000 or m[4] > 400_000_000]
    assert dropped["messages"] == len(before) - len(after) and counts["messages"] == len(after)
    assert [m for m in after if m[4] < 300_000_000 or m[4] > 400_000_000] == kept  # every valid chunk, intact
    # of 0.3-0.4 s only the parts of the boundary steps in the neighbouring chunks are left
    assert {m[4] for m in after if 300_000_000 <= m[4] <= 400_000_000} == {300_000_000, 400_000_000}

    from mcap_damage import corrupt_chunk

    corrupt_chunk(good, tmp_path / "first.mcap", 0)  # the chunk that holds every schema and channel record
    counts = recover(tmp_path / "first.mcap", tmp_path / "first_fixed.mcap")
    after = _raw_messages(tmp_path / "first_fixed.mcap", complete=True)
    assert counts["dropped"]["chunks"] == 1 and counts["channels"] == len(TOPICS)  # from the summary
    assert min(m[4] for m in after) == 100_000_000
    assert [m for m in after if m[4] > 100_000_000] == [m for m in before if m[4] > 100_000_000]

    assert cli.main(["recover", str(bad), str(tmp_path / "text.mcap")]) == 0
    lines = capnotes.readouterr().out.splitlines()
    assert lines[0].endswith(f"; dropped 1 corrupt chunk ({dropped['messages']} messages)")
    assert lines[1].startswith(f"  dropped: corrupt chunk at byte {index.chunk_start_offset} (log time 0.300-0.400 s")


def test_a_chunk_crc_of_zero_is_not_computed_and_accepted(damaged, tmp_path):
    from mcap_damage import set_chunk_crc

    log, good, _, index, k = damaged
    zero = tmp_path / "zero.mcap"
    set_chunk_crc(good, zero, k, 0)
    assert np.array_equal(series_from_mcap(zero)["wrench"], log.wrench)
    assert sum(1 for _ in iter_messages(zero)) == len(log.t) * len(TOPICS)
    assert recover(zero, tmp_path / "fixed.mcap")["dropped"]["chunks"] == 0
    wrong = tmp_path / "wrong.mcap"
    set_chunk_crc(good, wrong, k, 1)  # the same bytes under a wrong CRC: rejected
    assert series_from_mcap(wrong)["corrupt"].offset == index.chunk_start_offset


# --- runs that ended early -------------------------------------------------------------------

def test_expected_end_is_the_step_owners_stop_time():
    from avic_sim.recording.series import expected_end_s

    sc = load_scenario("flat")
    assert expected_end_s({"nodes": {"plant_sim": {"stop_after_s": 2.0}}, "stop_after_s": 3.0}, sc) == 2.0
    assert expected_end_s({"nodes": {"servo_bridge": {"stop_after_s": 0.0}}}, sc) == sc.duration_s
    assert expected_end_s({"nodes": {"plant_sim": {"stop_after_s": -1.0}}}, sc) is None
    assert expected_end_s({"nodes": {}, "stop_after_s": 0.7}, sc) == 0.7  # the recorder's, truncated file
    assert expected_end_s({"nodes": {"avic_sim.simulator": {"duration_s": 1.5}}}, sc) == 1.5
    assert expected_end_s({}, sc) == sc.duration_s == 10.0


def test_analyze_says_when_a_run_ended_early(batch, tmp_path, capnotes):
    log, _, _, path = batch
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # the writer was killed
    assert cli.main(["analyze", str(cut), "--json"]) == 3
    out, err = capnotes.readouterr()
    recording = json.loads(out)["recording"]
    end = recording["end_s"]
    assert recording["truncated"] and not recording["complete"] and 0.1 < end < 0.5
    assert err == (f"avic analyze: {cut}: not closed (truncated): analysed up to its last complete chunk "
                   f"({end:.3f} s of 0.600 s); `avic recover` makes it a complete file\n")

    short = tmp_path / "short.mcap"
    recover(cut, short)  # a complete file of a run that stopped at `end`
    plots = tmp_path / "plots"
    assert cli.main(["analyze", str(short), "--plot", str(plots)]) == 3
    note = (f"the run ended early: its last step is at {end:.3f} s of 0.600 s "
            f"({round(end * 1000) + 1} of 601 steps)")
    assert capnotes.readouterr().err == f"avic analyze: {short}: {note}\n"
    assert f"(**incomplete**: {note}, " in (plots / "report.md").read_text()


def test_a_run_stopped_by_a_signal_says_so_in_place_of_ended_early():
    """avic_run_end run_stopped (the recorder's, closing on a SIGINT before the run's end): the
    note names the stop; the recorder's count, made up to the stop, is taken as it is."""
    from avic_sim.recording.series import recording_status

    sc = load_scenario("flat")
    run = {"nodes": {"plant_sim": {"stop_after_s": 0.6}}, "run_stopped": "SIGINT", "steps_missing": '{"/wrench": 0}'}
    status = recording_status(np.arange(151) * 1e-3, run, sc, False, None)
    assert status["notes"] == ["the run was stopped (SIGINT): its last step is at 0.150 s of 0.600 s "
                               "(151 of 601 steps)"]
    assert not status["complete"] and status["recorder_steps_missing"] == {}
    del run["run_stopped"]
    assert recording_status(np.arange(151) * 1e-3, run, sc, False, None)["notes"][0].startswith("the run ended early")


def test_analyze_says_when_the_recorder_missed_steps(batch, tmp_path, capnotes):
    log = batch[0]
    path = tmp_path / "missed.mcap"
    write_run_mcap(log, path, metadata={"steps_missing": {"/clock": 2, "/wrench": 0}})
    assert cli.main(["analyze", str(path), "--json"]) == 3
    out, err = capnotes.readouterr()
    recording = json.loads(out)["recording"]
    assert not recording["complete"] and recording["recorder_steps_missing"] == {"/clock": 2}
    assert err == f"avic analyze: {path}: the recorder missed steps: /clock 2\n"


# --- stray messages ----------------------------------------------------------------------------

MS = 1_000_000
STRAYS = {  # stray messages, each (after, topic, stamp, like): values of the step `like`, written after step `after`
    "one /wrench stamped 1e9 s": ([(100 * MS, "/wrench", 10**18, 0)], {"/wrench": [10**18]}),
    "near-future stamps": ([(100 * MS, "/wrench", 103 * MS, 0), (100 * MS, "/wrench", 102 * MS + MS // 2, 0),
                            (599 * MS, "/wrench", 602 * MS, 0)], {"/wrench": [103 * MS, 102 * MS + MS // 2, 602 * MS]}),
    "a stamp before the first step": ([(100 * MS, "/wrench", -MS, 0)], {"/wrench": [-MS]}),
    "a duplicate": ([(200 * MS, "/wrench", 200 * MS, 0), (200 * MS, "/commanded_pose", 200 * MS, 0)],
                    {"/wrench": [200 * MS], "/commanded_pose": [200 * MS]}),
    "on the owner's topic": ([(100 * MS, "/joint_states", 104 * MS, 0), (300 * MS, "/joint_states", 10**15, 0)],
                             {"/joint_states": [104 * MS, 10**15]}),
}


def _metrics_close(a, b, tol=1e-12):
    """The same metrics, every number to tol (NaN and None equal)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_metrics_close(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_metrics_close(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return (np.isnan(a) and np.isnan(b)) or abs(a - b) <= tol * max(1.0, abs(a))
    return a == b


@pytest.mark.parametrize("case", list(STRAYS))
def test_stray_messages_leave_a_lockstep_run_and_its_metrics_as_they_are(case, batch, tmp_path, capnotes):
    """A recording holds what was on the wire: a message stamped for no step of the run (ahead of
    the owner, past its last step, off the grid, before step 0) or a step's second message with
    other values is left out of the analysis and named, on stderr and in --json. The run stays
    complete, its 601 steps, and its metrics are those of the same recording without them."""
    _, metrics, _, clean = batch
    strays, stamps = STRAYS[case]
    path = with_strays(clean, tmp_path / "stray.mcap", strays)
    assert cli.main(["analyze", str(path), "--json"]) == 0
    out, err = capnotes.readouterr()
    printed = json.loads(out)
    recording = printed.pop("recording")
    assert _metrics_close(printed, json.loads(json.dumps(metrics))), case
    assert recording["complete"] and recording["notes"] == [] and recording["steps"] == 601
    assert recording["end_s"] == DURATION and recording["steps_missing"] == 0
    assert recording["stray_messages"] == {t: len(s) for t, s in stamps.items()}
    listed = ", ".join(f"{t} {len(s)} (stamped {', '.join(f'{ns / 1e9:.6f}' for ns in s)} s)"
                       for t, s in sorted(stamps.items()))
    note = ("stray messages left out (stamped for no step of the run, or a step's second message that differs): "
            + listed)
    assert recording["stray_note"] == note and err == f"avic analyze: {path}: {note}\n"


def test_a_resent_step_is_no_stray_and_a_missing_step_still_missing(batch, tmp_path, capnotes):
    """A step sent again as it was (the owner's resend, the chain's answer from its cache) is no
    stray; a step lost is still missing, beside a stray message, and the report says both."""
    _, metrics, _, clean = batch
    resent = with_strays(clean, tmp_path / "resent.mcap", [(0, t, 0, 0) for t in ("/joint_states", "/wrench")]
                         + [(300 * MS, "/wrench", 300 * MS, 300 * MS)])
    assert cli.main(["analyze", str(resent), "--json"]) == 0
    out, err = capnotes.readouterr()
    printed = json.loads(out)
    assert printed.pop("recording")["stray_messages"] == {} and err == ""
    assert _metrics_close(printed, json.loads(json.dumps(metrics)))

    lost = with_strays(clean, tmp_path / "lost.mcap", [(100 * MS, "/wrench", 10**18, 0)], drop=[("/wrench", 300 * MS)])
    plots = tmp_path / "plots"
    assert cli.main(["analyze", str(lost), "--plot", str(plots)]) == 3
    err = capnotes.readouterr().err
    missing = "1 of the 601 steps up to 0.600 s are missing from /wrench"
    stray = ("stray messages left out (stamped for no step of the run, or a step's second message that differs): "
             "/wrench 1 (stamped 1000000000.000000 s)")
    assert err == f"avic analyze: {lost}: {missing}\navic analyze: {lost}: {stray}\n"
    assert f"(**incomplete**: {missing}, " in (plots / "report.md").read_text()
    assert f" messages; {stray})" in (plots / "report.md").read_text()


def test_a_recorder_that_counted_a_stray_stamp_as_a_negative_miss_missed_nothing(batch, tmp_path, capnotes):
    path = tmp_path / "old.mcap"
    write_run_mcap(batch[0], path, metadata={"steps_missing": {"/wrench": -1, "/clock": 0}})
    assert cli.main(["analyze", str(path), "--json"]) == 0
    assert json.loads(capnotes.readouterr().out)["recording"]["recorder_steps_missing"] == {}


# --- a failed run ------------------------------------------------------------------------------

CAUSE = "FAULT: ft_sensor_driver: F/T fault latched: sensor status 0x80000000; drives quick-stopped"
OWN = ("/joint_states", "/clock")
RECORDED = [t for t in TOPICS if t not in ("/impedance_controller/mode", "/ik_resolver/manipulability")]


def test_a_failed_lockstep_run_is_judged_by_its_owners_steps_up_to_its_end(batch, tmp_path, capnotes):
    """Observed: `run_hw.sh flat --emulate --inject ft_status@1` (lockstep): the F/T fault latched,
    servo_bridge ran its quick stop, publishing /joint_states and /clock with no answer, the
    loaded recorder lost some /joint_states, then /run_end; `avic analyze` named the quick
    stop's /joint_states stray and the recorder "missed" 2900 steps of a run that had ended.
    Here: the chain answers steps 0..100 (/wrench 50 lost), the owner cycles on to 162
    (/joint_states 120, 121, 140 lost) and stamps its /run_end 0.150 s (written once it is at
    0.152 s: its clock lags its loop); one /wrench of another publisher is stamped 0.400 s. The
    run's last step is 0.150 s; /joint_states misses 3 steps up to it, /wrench 1 up to the last
    step the chain answered; the owner's cycles after its /run_end (151..162, /joint_states 155
    lost: /clock shows the step) are no stray, the /wrench at 0.400 s is."""
    _, _, _, clean = batch
    answers = [t for t in RECORDED if t not in OWN]
    drop = {(t, k * MS) for t in answers for k in range(101, 601)} | {(t, k * MS) for t in OWN for k in range(163, 601)}
    drop |= {("/joint_states", k * MS) for k in (120, 121, 140, 155)} | {("/wrench", 50 * MS)}
    nodes = {"servo_bridge": {"timing": "lockstep", "stop_after_s": DURATION}}
    missing = {**{t: 0 for t in RECORDED}, "/joint_states": 3, "/wrench": 1}   # the recorder's: below
    end = {"nodes": json.dumps(nodes), "message_counts": "{}", "wall_time_s": "1.0",
           "run_failed": f"servo_bridge: {CAUSE}", "steps_missing": json.dumps(missing), "run_end_ns": str(150 * MS)}
    path = with_strays(clean, tmp_path / "failed.mcap", [(130 * MS, "/wrench", 400 * MS, 0)], drop,
                       run_end=(152 * MS, 150 * MS, CAUSE), end=end)
    assert cli.main(["analyze", str(path), "--json"]) == 3
    out, err = capnotes.readouterr()
    recording = json.loads(out)["recording"]
    notes = [f"the run failed: servo_bridge: {CAUSE}",
             "the run ended early: its last step is at 0.150 s of 0.600 s (151 of 601 steps)",
             "1 of the 101 steps up to 0.100 s are missing from /wrench",
             "the recorder missed steps: /joint_states 3, /wrench 1"]
    stray = ("stray messages left out (stamped for no step of the run, or a step's second message that differs): "
             "/wrench 1 (stamped 0.400000 s)")
    assert recording["notes"] == notes and recording["stray_note"] == stray
    assert err == "".join(f"avic analyze: {path}: {line}\n" for line in notes + [stray])
    assert (recording["end_s"], recording["steps"], recording["steps_after_end"]) == (0.15, 100, 12)
    log = run_log_from_mcap(path)
    assert log.t[-1] == 0.1 and len(log.t) == 100   # the steps /wrench has, up to the run's end

    # a recorder that counted the whole duration (no run_end_ns): its count is not taken
    old = with_strays(path, tmp_path / "old.mcap", end={**{k: v for k, v in end.items() if k != "run_end_ns"},
                                                       "steps_missing": json.dumps({"/wrench": 501})})
    assert cli.main(["analyze", str(old), "--json"]) == 3
    assert json.loads(capnotes.readouterr().out)["recording"]["notes"] == notes[:3]

    # the recorder, from the stamps it received, the stray one included: the same count
    from avic_sim.recording.steps import RUN_END_NS, recorded_steps_missing, recorded_stray

    stamps = {t: [k * MS for k in range(601) if (t, k * MS) not in drop] for t in RECORDED}
    stamps["/wrench"].append(400 * MS)
    assert recorded_steps_missing(stamps, nodes, MS, 601, 600 * MS, None, 150 * MS) == (missing, "")
    assert {t: s.tolist() for t, s in recorded_stray(stamps, nodes, MS, 601, 150 * MS).items()} == \
        {"/wrench": [400 * MS]} and RUN_END_NS == "run_end_ns"
    assert recorded_steps_missing(stamps, nodes, MS, 601, 600 * MS)[0]["/wrench"] == 601 - 100   # as if complete
    from avic_sim.nodes.recorder import run_metadata_end

    record = run_metadata_end(nodes, {}, missing, 1.0, f"servo_bridge: {CAUSE}", "", 150 * MS)
    assert record["run_end_ns"] == "150000000" and "run_end_ns" not in run_metadata_end(nodes, {}, missing, 1.0, "")


@pytest.mark.parametrize("indexed", [True, False], ids=["indexed", "walked"])
def test_the_scan_takes_arrival_times_from_the_publish_times_not_the_log_times(tmp_path, indexed):
    """A recording logs on the run's clock (recording.run_clock) and keeps the wall clock of each
    message's arrival as its publish time: the analysis reads arrivals from the publish times, in a
    chunk its message index covers (which holds only log times) and in one walked record by record."""
    from avic_ros.messages import cdr, wrench_stamped
    from avic_sim.recording.run_clock import RunClock
    from avic_sim.recording.scan import FastScan

    path = tmp_path / "run.mcap"
    writer = McapRunWriter(path, flush_wall_s=None)
    writer.add_channel("/wrench", TOPICS["/wrench"])
    clock = RunClock({"/wrench": TOPICS["/wrench"]})
    arrivals = [1_800_000_000_000_000_000 + 7_000_000 * k for k in range(5)]     # the wall clock, 7 ms apart
    for k, wall in enumerate(arrivals):
        data = cdr(wrench_stamped(k * 1_000_000, [float(k)] * 6))
        writer.write_serialized("/wrench", data, clock.log_time("/wrench", data), wall)
    writer.close()
    if not indexed:   # the same file with its message indexes gone: every record walked
        from mcap.reader import make_reader
        from mcap.writer import Writer

        stripped = tmp_path / "stripped.mcap"
        with open(path, "rb") as f, open(stripped, "wb") as out:
            reader = make_reader(f)
            w = Writer(out, use_chunking=False)
            w.start(profile="ros2")
            ids = {}
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                if channel.id not in ids:
                    sid = w.register_schema(schema.name, schema.encoding, schema.data)
                    ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
                w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            w.finish()
        path = stripped
    cols = next(iter(FastScan(["/wrench"]).scan(path).columns.values())).columns()
    assert cols["received_ns"].tolist() == arrivals
    assert cols["stamp_ns"].tolist() == [k * 1_000_000 for k in range(5)]
    assert [m.log_time_ns for m in iter_messages(path, ["/wrench"])] == [k * 1_000_000 for k in range(5)]
