"""PipedRunWriter (avic_sim/recording/piped.py): the composed chain's MCAP file written by a
process of its own. The same file as McapRunWriter's; a full buffer counted, never waited for;
the end of the pipe (the parent gone, SIGKILL included) leaves every message handed over for
`avic recover`; a write the process cannot do comes back to the parent as its OSError."""
import errno
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from avic_sim import cli
from avic_sim.recording import piped
from avic_sim.recording.piped import FRAME, PipedRunWriter
from avic_sim.recording.reader import is_complete, iter_raw_messages, read_metadata
from avic_sim.recording.schemas import cdr_encoder
from avic_sim.recording.writer import McapRunWriter

REPO = Path(__file__).resolve().parents[1]
TOPIC, TYPE = "/ik_resolver/manipulability", "std_msgs/msg/Float64"


def _float64(value: float) -> bytes:
    return cdr_encoder(TYPE)({"data": value})


def _messages(path, complete=True) -> list[tuple[str, bytes, int]]:
    return [(channel.topic, message.data, message.log_time)
            for _, channel, message in iter_raw_messages(path)] if complete else _recovered(path)


def _recovered(path) -> list[tuple[str, bytes, int]]:
    fixed = Path(f"{path}.fixed.mcap")
    assert cli.main(["recover", str(path), str(fixed)]) == 0
    return _messages(fixed)


def _gone(pid: int, timeout_s: float = 60.0) -> bool:
    """pid has ended (or is a zombie) within timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(") ")[-1].startswith("Z"):
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.02)
    return False


def _flushed(writer: PipedRunWriter, timeout_s: float = 60.0) -> None:
    """Hand all of writer's buffer to the pipe (the process reads it meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while writer._buffer and time.monotonic() < deadline:
        writer.flush()
        time.sleep(0.005)
    assert not writer._buffer


def test_a_piped_writer_writes_the_file_mcap_run_writer_writes(tmp_path):
    """The same records as McapRunWriter of the same calls: channels (type, QoS), the run's
    metadata, every message in order with its log time, the end record; a complete file."""
    end = {"steps_missing": "{}", "wall_time_s": "1.5"}
    files = {}
    for name, kind in (("piped", PipedRunWriter), ("direct", McapRunWriter)):
        writer = kind(tmp_path / f"{name}.mcap", metadata={"scenario": "flat"}, compression="none")
        writer.add_channel(TOPIC, TYPE, "qos: 1")
        writer.add_channel("/joint_command", "std_msgs/msg/Float64")
        for k in range(300):
            assert writer.write_serialized(TOPIC if k % 3 else "/joint_command", _float64(k / 7), k * 1_000_000)
            if k % 12 == 0:
                writer.flush_if_due()
        assert writer.close(end) == {TOPIC: 200, "/joint_command": 100}
        files[name] = tmp_path / f"{name}.mcap"
    assert is_complete(files["piped"])
    assert _messages(files["piped"]) == _messages(files["direct"])
    assert len(_messages(files["piped"])) == 300
    assert read_metadata(files["piped"]) == read_metadata(files["direct"]) == {
        "avic_run": {"scenario": "flat"}, "avic_run_end": end}
    from mcap.reader import make_reader
    channels = {}
    for path in files.values():
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
            channels[path.stem] = sorted((c.topic, c.message_encoding, c.metadata["offered_qos_profiles"],
                                          summary.schemas[c.schema_id].name) for c in summary.channels.values())
    assert channels["piped"] == channels["direct"]


def test_a_piped_writer_with_its_buffer_full_counts_what_it_refused_and_writes_the_rest(tmp_path, monkeypatch):
    """With `limit` bytes waiting for the pipe, write_serialized takes nothing more (False),
    counted per topic: a publisher never waits for the file. What it took is in the file."""
    monkeypatch.setattr(piped, "SEND_S", 3600.0)   # nothing handed over but by flush()
    data = _float64(1.0)
    limit = 4096 + 10 * (FRAME.size + len(data))   # the channel frames and ten messages
    writer = PipedRunWriter(tmp_path / "full.mcap", compression="none", limit=limit)
    writer.add_channel(TOPIC, TYPE)
    writer.add_channel("/joint_command", TYPE)
    header = len(writer._buffer)
    room = (limit - header) // (FRAME.size + len(data))
    taken = [writer.write_serialized(TOPIC if k % 2 else "/joint_command", _float64(k), k) for k in range(room + 6)]
    assert taken == [True] * room + [False] * 6
    assert writer.overflow == {TOPIC: 3, "/joint_command": 3} and writer.message_count == room
    _flushed(writer)
    assert writer.write_serialized(TOPIC, _float64(-1.0), 10**9)   # room again
    assert sum(writer.close().values()) == room + 1
    assert [ns for _, _, ns in _messages(tmp_path / "full.mcap")] == [*range(room), 10**9]


def test_flush_if_due_hands_the_buffer_over_once_send_s_passed_not_at_every_call(tmp_path, monkeypatch):
    """A step's end calls flush_if_due: the buffer goes to the pipe (waking the writing process)
    once SEND_S passed since the last hand-over, not at every call; flush() hands it over now."""
    monkeypatch.setattr(piped, "SEND_S", 0.5)
    writer = PipedRunWriter(tmp_path / "due.mcap", compression="none")
    writer.add_channel(TOPIC, TYPE)
    writer.flush()
    assert not writer._buffer
    writer.write_serialized(TOPIC, _float64(1.0), 1)
    assert writer.flush_if_due() is False and writer._buffer      # SEND_S not passed: kept
    time.sleep(0.5)
    assert writer.flush_if_due() is True and not writer._buffer
    writer.write_serialized(TOPIC, _float64(2.0), 2)
    writer.flush()
    assert not writer._buffer
    assert writer.close() == {TOPIC: 2}


def test_a_writer_that_never_idles_hands_its_messages_over_as_they_come(tmp_path):
    """No flush_if_due at all (a lockstep chain's recording thread, never idle): write_serialized
    hands the buffer to the pipe every SEND_S, so the file grows during the run (a kill then
    loses no more than in free-run), its chunks closed by the writing process."""
    path = tmp_path / "busy.mcap"
    writer = PipedRunWriter(path, compression="none", flush_period_ns=10_000_000)
    writer.add_channel(TOPIC, TYPE)
    deadline, k, on_disk = time.monotonic() + 60, 0, []
    while len(on_disk) < 100 and time.monotonic() < deadline:
        writer.write_serialized(TOPIC, _float64(k), k * 1_000_000)
        k += 1
        time.sleep(0.001)
        if k % 100 == 0:
            copy = tmp_path / "copy.mcap"
            copy.write_bytes(path.read_bytes())
            on_disk = _recovered(copy) if copy.stat().st_size > 2000 else []
    assert len(on_disk) >= 100 and writer.message_count == k
    assert [ns for _, _, ns in on_disk] == [j * 1_000_000 for j in range(len(on_disk))]
    writer.close()


def test_the_writing_process_leaves_all_it_was_handed_when_its_pipe_ends(tmp_path):
    """abandon() (and any end of the pipe without close()): the process writes what it got,
    then leaves the file without its summary, as a killed writer would; `avic recover` reads
    every message."""
    path = tmp_path / "eof.mcap"
    writer = PipedRunWriter(path, compression="none")
    writer.add_channel(TOPIC, TYPE)
    for k in range(500):
        writer.write_serialized(TOPIC, _float64(k), k * 1_000_000)
    _flushed(writer)
    writer.abandon()
    assert _gone(writer.pid) and not is_complete(path)
    assert [ns for _, _, ns in _recovered(path)] == [k * 1_000_000 for k in range(500)]


PARENT = textwrap.dedent("""
    import sys, time
    from avic_sim.recording.piped import PipedRunWriter
    from avic_sim.recording.schemas import cdr_encoder
    writer = PipedRunWriter(sys.argv[1], compression="none")
    writer.add_channel("/ik_resolver/manipulability", "std_msgs/msg/Float64")
    encode = cdr_encoder("std_msgs/msg/Float64")
    for k in range(2000):
        writer.write_serialized("/ik_resolver/manipulability", encode({"data": float(k)}), k * 1_000_000)
        writer.flush_if_due()
    while writer._buffer:
        writer.flush_if_due()
        time.sleep(0.005)
    print(writer.pid, flush=True)
    time.sleep(600)   # until the test kills it
""")


def test_a_sigkill_of_the_parent_loses_nothing_it_handed_to_the_writing_process(tmp_path):
    """The chain's process SIGKILLed: its end of the pipe closes, the writing process (not
    signalled: SIGINT and SIGTERM it ignores) writes all it was handed and ends; the file,
    without its summary, is made whole by `avic recover` with every message."""
    path = tmp_path / "killed.mcap"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(path)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60
        while path.read_bytes()[:8] != b"\x89MCAP0\r\n" and time.monotonic() < deadline:
            time.sleep(0.01)           # the process is past its start-up
        os.kill(child, signal.SIGTERM)   # what a stop of the run's processes may send it: ignored
        os.kill(parent.pid, signal.SIGKILL)   # this test's own process
        assert parent.wait(timeout=30) == -signal.SIGKILL
    finally:
        if parent.poll() is None:
            parent.kill()
    assert _gone(child)
    assert not is_complete(path)
    assert [ns for _, _, ns in _recovered(path)] == [k * 1_000_000 for k in range(2000)]


def test_a_write_the_process_cannot_do_comes_back_as_its_oserror_and_the_part_written_is_recoverable(tmp_path):
    """The file stops growing mid-run (the process's RLIMIT_FSIZE: EFBIG, as ENOSPC on a full
    disk): the process says why and ends; the parent's next flush_if_due raises that OSError,
    and keeps raising it; what reached the disk is recovered, the first messages in order."""
    path = tmp_path / "full.mcap"
    writer = PipedRunWriter(path, compression="none", flush_period_ns=10_000_000)
    writer.add_channel(TOPIC, TYPE)
    for k in range(300):
        writer.write_serialized(TOPIC, _float64(k), k * 1_000_000)
    _flushed(writer)
    deadline = time.monotonic() + 60
    while path.stat().st_size < 2000 and time.monotonic() < deadline:
        time.sleep(0.01)
    before = tmp_path / "before.mcap"
    before.write_bytes(path.read_bytes())
    resource.prlimit(writer.pid, resource.RLIMIT_FSIZE, (before.stat().st_size + 3000, resource.RLIM_INFINITY))
    k, raised = 300, None
    while raised is None and time.monotonic() < deadline:
        try:
            writer.write_serialized(TOPIC, _float64(k), k * 1_000_000)
            k += 1
            writer.flush_if_due()
        except OSError as exc:
            raised = exc
        time.sleep(0.001)
    assert raised is not None and raised.errno == errno.EFBIG and raised.strerror == "File too large"
    with pytest.raises(OSError, match="File too large"):
        writer.flush_if_due()
    writer.abandon()
    stamps = [ns for _, _, ns in _recovered(path)]
    assert len(stamps) >= max(len(_recovered(before)), 1) and stamps == [k * 1_000_000 for k in range(len(stamps))]


def test_a_file_that_cannot_be_opened_fails_in_the_parent_at_once(tmp_path):
    """The output is a directory: OSError from the constructor, no process started."""
    (tmp_path / "run.mcap").mkdir()
    with pytest.raises(IsADirectoryError):
        PipedRunWriter(tmp_path / "run.mcap")


def _step_messages(period_ns: int, steps: int):
    """(topic, CDR, stamp ns) of /joint_states, /wrench and /commanded_pose for each step."""
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    out = []
    for k in range(steps):
        ns = k * period_ns
        sec, nanosec = divmod(ns, 1_000_000_000)
        js, w, pose = JointState(), WrenchStamped(), PoseStamped()
        for msg in (js, w, pose):
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        js.name, js.position = ["q1", "q2", "q3"], [0.3 + 1e-3 * k, 0.5, 0.2]
        w.wrench.force.x = 1.0
        pose.pose.position.x, pose.pose.position.y = 0.5, 0.1
        out += [("/joint_states", serialize_message(js), ns), ("/wrench", serialize_message(w), ns),
                ("/commanded_pose", serialize_message(pose), ns)]
    return out


def test_the_writing_process_derives_the_markers_and_counts_them_in_the_end_record(tmp_path, capfd):
    """derive (the composed recorder's /markers): the writing process makes a MarkerArray of each
    due step, at markers_hz of the stamps (here 50 Hz of 1 kHz steps: every 20th), logged at the
    step's stamp, the arm at that step's joint angles; the end record's message_counts has them.
    A factory that cannot be made says so on stderr; the file is written all the same."""
    import json

    from avic_control.scenario import load_scenario
    from avic_ros.topics import MARKERS
    from avic_sim.nodes.recorder import RecordedMarkers
    from avic_sim.recording.reader import iter_messages

    sc = load_scenario("flat")
    path = tmp_path / "derived.mcap"
    writer = PipedRunWriter(path, compression="none", derive=RecordedMarkers.spec(sc, 50.0))
    types = {"/joint_states": "sensor_msgs/msg/JointState", "/wrench": "geometry_msgs/msg/WrenchStamped",
             "/commanded_pose": "geometry_msgs/msg/PoseStamped"}
    for topic, type_name in types.items():
        writer.add_channel(topic, type_name)
    for topic, data, ns in _step_messages(1_000_000, 100):
        assert writer.write_serialized(topic, data, ns)
    counts = writer.close({"message_counts": json.dumps({t: 100 for t in types})})
    assert counts == {t: 100 for t in types}
    markers = [m for m in iter_messages(path, [MARKERS])]
    assert [m.log_time_ns for m in markers] == [k * 20_000_000 for k in range(5)]
    first = markers[1].message.markers
    assert {mk.ns for mk in first} >= {"links", "joints", "tool", "surface"}
    assert json.loads(read_metadata(path)["avic_run_end"]["message_counts"]) == {**{t: 100 for t in types}, MARKERS: 5}

    broken = PipedRunWriter(tmp_path / "plain.mcap", compression="none",
                            derive={"factory": "avic_sim.no_such_module:Nothing", "args": {}})
    broken.add_channel(TOPIC, TYPE)
    assert broken.write_serialized(TOPIC, _float64(1.0), 1)
    broken.close()
    assert _messages(tmp_path / "plain.mcap") == [(TOPIC, _float64(1.0), 1)]
    assert "recording process: no avic_sim.no_such_module:Nothing: ModuleNotFoundError" in capfd.readouterr().err
