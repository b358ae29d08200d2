"""`avic replay` (avic_sim/replay.py, avic_sim/nodes/replayer.py): the schedule without ROS (rate,
topic filter, steps, /clock, bad input), then live: a lockstep 0.5 s run of the whole graph is
recorded, its /wrench replayed (lockstep, with /clock) into a fresh impedance_controller, whose
answers must equal the recorded ones byte for byte, and differ with another gamma; a timed
replay keeps its rate; the file `avic replay --out` writes of a whole run is analysed as that
run; an unanswered step is resent, then the replay fails.
"""
from __future__ import annotations

import json
import struct
import time
import warnings

import pytest
from ros_processes import NODE_MODULES, REPO_ROOT

from avic_ros.topics import stamp_ns
from avic_sim import cli
from avic_sim.recording.reader import TruncatedRecordingWarning
from avic_sim.recording.schemas import message_definition, schema_is_stamped
from avic_sim.recording.writer import McapRunWriter
from avic_sim.replay import (Qos, Record, ReplayError, clock_cdr, iter_records, lockstep_steps,
                             make_plan, parse_qos, read_channels, select_topics, timed_events)

S = 1_000_000_000
MS = 1_000_000


# --- the plan, without ROS -------------------------------------------------------------------

def _wrench(ns: int, fx: float) -> dict:
    return {"header": {"stamp": {"sec": ns // S, "nanosec": ns % S}, "frame_id": "base_link"},
            "wrench": {"force": {"x": fx, "y": 0.0, "z": 0.0}, "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}


def _write(path, messages, **options):
    """messages: (topic, log time = publish time (ns), message dict); /wrench, /commanded_pose, /impedance_controller/mode."""
    types = {"/wrench": "geometry_msgs/msg/WrenchStamped", "/commanded_pose": "geometry_msgs/msg/PoseStamped",
             "/impedance_controller/mode": "std_msgs/msg/String"}
    with McapRunWriter(path, **options) as writer:
        for topic, type_name in types.items():
            writer.add_channel(topic, type_name)
        for topic, log_ns, msg in messages:
            writer.write_message(topic, msg, log_ns)
    return path


def _pose(ns: int) -> dict:
    return {"header": {"stamp": {"sec": ns // S, "nanosec": ns % S}, "frame_id": "base_link"},
            "pose": {"position": {"x": 0.1, "y": 0.2, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


@pytest.fixture
def small(tmp_path):
    """Three /wrench stamped 0, 10, 20 ms, logged at 5 s + 0, 1, 3 ms; a mode and a pose between."""
    return _write(tmp_path / "small.mcap", [
        ("/wrench", 5 * S, _wrench(0, 1.0)),
        ("/impedance_controller/mode", 5 * S + MS // 2, {"data": "free"}),
        ("/wrench", 5 * S + MS, _wrench(10 * MS, 2.0)),
        ("/commanded_pose", 5 * S + 2 * MS, _pose(10 * MS)),
        ("/wrench", 5 * S + 3 * MS, _wrench(20 * MS, 3.0)),
    ])


def test_timed_offsets_are_the_receive_times_divided_by_the_rate(small):
    channels = read_channels(small)
    records = list(iter_records(small, ["/wrench"], channels))
    assert [r.received_ns - 5 * S for r in records] == [0, MS, 3 * MS]
    assert [r.stamp_ns for r in records] == [0, 10 * MS, 20 * MS]
    offsets = {rate: [e.offset_ns for e in timed_events(records, rate)] for rate in (1, 2, 0.5, 0)}
    assert offsets == {1: [0, MS, 3 * MS], 2: [0, MS // 2, 3 * MS // 2], 0.5: [0, 2 * MS, 6 * MS], 0: [0, 0, 0]}
    by_stamp = [e.offset_ns for e in timed_events(records, 2, timing="stamp")]
    assert by_stamp == [0, 5 * MS, 10 * MS]  # the simulated time at twice its speed


def test_topic_filter_keeps_file_order_and_the_recorded_bytes(small):
    from avic_sim.recording.schemas import cdr_encoder

    plan = make_plan(small, ["/wrench", "/impedance_controller/mode"])
    events = list(plan.schedule())
    assert [e.topic for e in events] == ["/wrench", "/impedance_controller/mode", "/wrench", "/wrench"]
    assert [e.offset_ns for e in events] == [0, MS // 2, MS, 3 * MS]
    encode = cdr_encoder("geometry_msgs/msg/WrenchStamped")
    assert events[2].data == encode(_wrench(10 * MS, 2.0))  # as recorded, not re-encoded
    assert plan.total() == 4 and plan.publishers()["/wrench"] == ("geometry_msgs/msg/WrenchStamped", Qos())
    everything = make_plan(small)
    assert everything.topics == ["/commanded_pose", "/impedance_controller/mode", "/wrench"]


def test_clock_goes_before_each_new_stamp_and_never_back(small):
    records = list(iter_records(small, ["/wrench", "/commanded_pose"], read_channels(small)))
    events = list(timed_events(records, 1, clock=True))
    assert [(e.topic, e.offset_ns) for e in events] == [
        ("/clock", 0), ("/wrench", 0), ("/clock", MS), ("/wrench", MS), ("/commanded_pose", 2 * MS),
        ("/clock", 3 * MS), ("/wrench", 3 * MS)]
    assert [stamp_ns(e.data) for e in events if e.topic == "/clock"] == [0, 10 * MS, 20 * MS]
    assert clock_cdr(1 * S + 5) == b"\x00\x01\x00\x00" + struct.pack("<iI", 1, 5)


def test_lockstep_steps_by_stamp_reorder_and_drop_recorded_resends_and_late_messages():
    def rec(topic, stamp, tag=b""):
        data = b"\x00\x01\x00\x00" + struct.pack("<iI", stamp // S, stamp % S) + tag
        return Record(topic, 0, stamp, data)

    records = [Record("/mode", 0, None, b"m0"), rec("/w", 0), rec("/j", 0), rec("/w", 0, b"again"),
               Record("/mode", 0, None, b"m1"), rec("/j", MS), rec("/w", 0, b"resent"), rec("/j", 3 * MS),
               rec("/w", MS), rec("/j", 0, b"late"), rec("/w", 3 * MS), rec("/w", 4 * MS)]
    stats = {}
    steps = list(lockstep_steps(records, rate=0, clock=True, stats=stats, window=2))
    assert [s.stamp_ns for s in steps] == [0, MS, 3 * MS, 4 * MS]
    assert [[t for t, _ in s.messages] for s in steps] == [
        ["/clock", "/mode", "/w", "/j", "/mode"], ["/clock", "/j", "/w"], ["/clock", "/j", "/w"], ["/clock", "/w"]]
    assert steps[0].messages[2][1] == records[1].data  # the first of the recorded copies
    assert [stamp_ns(s.messages[0][1]) for s in steps] == [0, MS, 3 * MS, 4 * MS]  # /clock(t_k)
    assert [s.offset_ns for s in steps] == [0, 0, 0, 0]
    assert stats == {"duplicates": 2, "late": 1}  # two copies of /w(0); /j(0) after step 0 went out
    paced = [s.offset_ns for s in lockstep_steps(records, rate=0.5)]
    assert paced == [0, 2 * MS, 6 * MS, 8 * MS]
    assert [t for t, _ in next(lockstep_steps(records)).messages][0] == "/mode"  # no /clock unless asked


def test_bad_input_is_refused_with_what_the_file_has(small, tmp_path, capsys):
    channels = read_channels(small)
    with pytest.raises(ReplayError) as err:
        select_topics(channels, ["/wrench", "/joint_states"], path=small)
    text = str(err.value)
    assert text.startswith("/joint_states not in") and "/wrench (geometry_msgs/msg/WrenchStamped, 3 messages)" in text
    assert "/impedance_controller/mode (std_msgs/msg/String, 1 messages)" in text
    with pytest.raises(ReplayError, match="--clock"):
        select_topics({**channels, "/clock": channels["/wrench"]}, ["/clock"], clock=True)
    with pytest.raises(ReplayError, match="stamped"):
        make_plan(small, ["/impedance_controller/mode"], wait_for=["/commanded_pose"])
    with pytest.raises(ReplayError, match="type is unknown"):
        make_plan(small, ["/wrench"], wait_for=["/some/topic"])
    with pytest.raises(ReplayError, match="rate"):
        make_plan(small, ["/wrench"], rate=-1)
    cases = [([str(small), "--topics", "/nope"], "/nope not in"),
             ([str(tmp_path / "missing.mcap")], "no such file"),
             ([str(small), "--rate", "-2"], "--rate must be"),
             ([str(small), "--wait-for", "commanded_pose"], "absolute topic name")]
    for argv, message in cases:
        assert cli.main(["replay", *argv]) == 2
        err_text = capsys.readouterr().err
        assert err_text.startswith("avic replay: error:") and message in err_text, err_text
    (tmp_path / "not.mcap").write_bytes(b"hello, world")
    assert cli.main(["replay", str(tmp_path / "not.mcap")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_stamp_detection_and_recorded_qos():
    from avic_ros.topics import OPTIONAL_TOPICS, TOPICS

    stamped = {t: schema_is_stamped(message_definition(ty)) for t, ty in {**TOPICS, **OPTIONAL_TOPICS}.items()}
    unstamped = {t for t, s in stamped.items() if not s}
    assert unstamped == {"/impedance_controller/mode", "/ik_resolver/manipulability"}
    assert schema_is_stamped("# comment\nuint8 OK=0\nstd_msgs/Header header\n") and not schema_is_stamped("float64 data\n")
    from avic_sim.recording.schemas import qos_yaml

    assert parse_qos(qos_yaml()) == Qos()
    assert parse_qos(qos_yaml("best_effort", "transient_local", depth=1)) == Qos("best_effort", "transient_local",
                                                                               "keep_last", 1)
    assert parse_qos("- reliability: 2\n  durability: 1\n  history: 1\n  depth: 5") == Qos(
        "best_effort", "transient_local", "keep_last", 5)
    assert parse_qos(None) == parse_qos("::: not yaml") == Qos()


def test_a_truncated_recording_replays_up_to_its_last_complete_chunk(tmp_path):
    path = _write(tmp_path / "cut.mcap", [("/wrench", k * MS, _wrench(k * MS, float(k))) for k in range(400)],
                  flush_period_ns=50 * MS, flush_wall_s=None, compression="none")
    data = path.read_bytes()
    cut = tmp_path / "cut_short.mcap"
    cut.write_bytes(data[:len(data) // 2])
    channels = read_channels(cut)
    assert channels["/wrench"].count is None and channels["/wrench"].stamped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = list(iter_records(cut, ["/wrench"], channels))
    assert any(issubclass(w.category, TruncatedRecordingWarning) for w in caught)
    stamps = [r.stamp_ns for r in records]
    assert 50 <= len(stamps) < 400 and stamps == [k * MS for k in range(len(stamps))]


def test_a_corrupt_chunk_stops_the_replay_naming_it(tmp_path):
    """8 bytes inverted in the chunk of 102-152 ms (51 messages) of an uncompressed file: the messages still
    parse, only the CRC shows the damage; the replay's reader stops there and names the chunk."""
    from mcap_damage import chunk_indexes, corrupt_chunk

    from avic_sim.recording.reader import CorruptChunkError

    path = _write(tmp_path / "good.mcap", [("/wrench", k * MS, _wrench(k * MS, float(k))) for k in range(400)],
                  flush_period_ns=50 * MS, flush_wall_s=None, compression="none")
    k = next(i for i, c in enumerate(chunk_indexes(path)) if c.message_start_time == 102 * MS)
    index = corrupt_chunk(path, tmp_path / "bad.mcap", k)
    channels = read_channels(tmp_path / "bad.mcap")
    assert channels["/wrench"].count == 400
    stamps = []
    with pytest.raises(CorruptChunkError, match=f"corrupt chunk at byte {index.chunk_start_offset} "
                                                r"\(log time 0.102-0.152 s from the first message, 51 messages\)"):
        for record in iter_records(tmp_path / "bad.mcap", ["/wrench"], channels):
            stamps.append(record.stamp_ns)
    assert stamps == [k * MS for k in range(102)]


def test_a_corrupt_chunk_met_by_avic_replay_is_its_one_line_exit_2(tmp_path, ros_processes):
    """The message was right, inside a 14-line traceback, exit 1."""
    from mcap_damage import chunk_indexes, corrupt_chunk

    from avic_sim.recording.reader import CorruptChunkError

    path = _write(tmp_path / "good.mcap", [("/wrench", k * MS, _wrench(k * MS, float(k))) for k in range(400)],
                  flush_period_ns=50 * MS, flush_wall_s=None, compression="none")
    k = next(i for i, c in enumerate(chunk_indexes(path)) if c.message_start_time == 102 * MS)
    bad = tmp_path / "bad.mcap"
    corrupt_chunk(path, bad, k)
    with pytest.raises(CorruptChunkError) as err:
        list(iter_records(bad, ["/wrench"], read_channels(bad)))
    replay = ros_processes.start_module("replay", "avic_sim.cli", "replay", str(bad), "--topics", "/wrench", "--rate",
                                        "0", "--discovery-timeout", "0.5", "--no-progress")
    assert replay.wait(60) == 2, replay.stderr()[-3000:]
    lines = replay.stderr().splitlines()
    assert lines[-1] == f"avic replay: error: {err.value}" and "Traceback" not in replay.stderr(), lines
    assert replay.stdout().startswith("replayed 102 messages in ") and "(failed): /wrench 102" in replay.stdout()


# --- live: replay into a fresh impedance_controller --------------------------------------------

DURATION = 0.5
OUTPUTS = ("/commanded_pose", "/impedance_controller/psi", "/impedance_controller/force_error",
           "/impedance_controller/desired_wrench")


def start(group, exe, *params):
    """A node as test_ros_graph starts it: its config file, then `-p` overrides."""
    args = ["--ros-args", "--params-file", str(REPO_ROOT / "config" / f"{exe}.yaml")]
    for p in params:
        args += ["-p", p]
    return group.start_module(exe, NODE_MODULES[exe], *args)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A lockstep 0.5 s run of the whole graph (flat, avic + dls-sa), as test_ros_graph runs it:
    its MCAP, and the controller's recorded answers {topic: {stamp: CDR bytes}}."""
    from ros_processes import RosProcessGroup

    from avic_ros.env import free_domain_id

    tmp = tmp_path_factory.mktemp("recorded")
    mcap = tmp / "run.mcap"
    group = RosProcessGroup(free_domain_id(), tmp / "ros_processes")
    common = ["scenario:=flat", f"stop_after_s:={DURATION}"]
    t0 = time.monotonic()
    try:
        procs = [start(group, "recorder", *common, f"output:={mcap}", "controller:=avic", "ik:=dls-sa"),
                 start(group, "ft_sensor_driver", *common),
                 start(group, "impedance_controller", *common, "controller:=avic"),
                 start(group, "ik_resolver", *common, "ik:=dls-sa"),
                 start(group, "plant_sim", *common)]
        for p in reversed(procs):
            assert p.wait(120) == 0, f"{p.name} failed:\n{p.stderr()[-2000:]}\n{p.stdout()[-2000:]}"
    finally:
        group.stop_all()
    channels = read_channels(mcap)
    answers = {t: {} for t in OUTPUTS}
    for r in iter_records(mcap, OUTPUTS, channels):
        answers[r.topic].setdefault(r.stamp_ns, r.data)
    steps = round(DURATION * 1000) + 1
    assert all(len(a) == steps for a in answers.values()), {t: len(a) for t, a in answers.items()}
    print(f"recorded the graph in {time.monotonic() - t0:.1f} s")
    return mcap, answers


def _collect(ros_client, topics):
    """Raw subscriptions of the test node: {topic: [(receive time, CDR bytes)]}."""
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy

    from avic_ros.messages import message_class
    from avic_ros.topics import TOPICS

    got = {t: [] for t in topics}
    qos = QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.RELIABLE)
    subs = [ros_client.node.create_subscription(message_class(TOPICS[t]), t,
                                                lambda d, t=t: got[t].append((time.monotonic(), d)), qos, raw=True)
            for t in topics]
    return got, subs


def _spin_while(ros_client, condition, timeout_s):
    deadline = time.monotonic() + timeout_s
    while condition() and time.monotonic() < deadline:
        ros_client.executor.spin_once(timeout_sec=0.02)


def _replay_into_controller(recorded, ros_processes, tmp_path, *controller_params):
    """Start impedance_controller (the recorded run's parameters, plus these) and `avic replay
    --topics /wrench --clock --wait-for OUTPUTS --out` as processes; return the controller's
    answers {topic: {stamp: bytes}} from the replay's --out file, what the replay published
    {topic: [bytes]}, and the replay's stats. (The answers are taken from --out, not from a
    subscription of the test: the lockstep flow-controls the replayer's own subscriptions
    only, a slower third reader could fall further behind than the publishers' history.)"""
    mcap, _ = recorded
    out = tmp_path / "replayed.mcap"
    ctrl = start(ros_processes, "impedance_controller", "scenario:=flat", f"stop_after_s:={DURATION}",
                 "controller:=avic", *controller_params)
    replay = ros_processes.start_module("replay", "avic_sim.cli", "replay", str(mcap), "--topics", "/wrench",
                                        "--clock", "--wait-for", *OUTPUTS, "--out", str(out), "--json")
    assert replay.wait(60) == 0, f"replay failed:\n{replay.stderr()[-3000:]}\n{ctrl.stderr()[-2000:]}"
    assert ctrl.wait(10) == 0, ctrl.stderr()[-2000:]  # stop_after_s: the replay drove it to its end
    stats = json.loads(replay.stdout())
    answers, published = {t: {} for t in OUTPUTS}, {"/wrench": [], "/clock": []}
    for r in iter_records(out, [*OUTPUTS, *published], read_channels(out)):
        if r.topic in published:
            published[r.topic].append(r.data)
        else:
            answers[r.topic].setdefault(r.stamp_ns, r.data)
    return answers, published, stats


def test_replay_into_a_fresh_controller_reproduces_its_recorded_output(recorded, ros_processes, tmp_path):
    t0 = time.monotonic()
    answers, published, stats = _replay_into_controller(recorded, ros_processes, tmp_path)
    steps = round(DURATION * 1000) + 1
    assert stats["exit_code"] == 0 and stats["complete"] and stats["steps"] == steps, stats
    mcap = recorded[0]
    wrench = [r.data for r in iter_records(mcap, ["/wrench"], read_channels(mcap))]
    resent = stats["resends"]
    assert len(published["/wrench"]) == steps + resent
    assert stats["duplicates"] + stats["late"] == len(wrench) - steps  # the recorded resends, dropped
    assert list(dict.fromkeys(published["/wrench"])) == list(dict.fromkeys(wrench))  # the recorded bytes, in order
    assert [stamp_ns(d) for d in published["/clock"]][:3] == [0, MS, 2 * MS]
    for topic in OUTPUTS:
        want, have = recorded[1][topic], answers[topic]
        assert sorted(have) == sorted(want), (topic, len(have), len(want))
        differ = [s for s in want if have[s] != want[s]]
        assert not differ, f"{topic}: {len(differ)} of {len(want)} steps differ, first at {differ[0] / 1e9} s"
    print(f"replay: {stats['steps']} steps, {stats['resends']} resends, {stats['wall_time_s']} s of replay, "
          f"{time.monotonic() - t0:.1f} s in all")


def test_replay_into_a_controller_with_another_gamma_differs(recorded, ros_processes, tmp_path):
    import numpy as np

    from avic_sim.recording.schemas import cdr_decoder

    answers, _, stats = _replay_into_controller(recorded, ros_processes, tmp_path, "gamma:=[0.01, 0.01]")
    assert stats["exit_code"] == 0 and stats["complete"], stats
    decode = cdr_decoder("geometry_msgs/msg/Vector3Stamped")
    want, have = recorded[1]["/impedance_controller/psi"], answers["/impedance_controller/psi"]
    assert sorted(have) == sorted(want)
    psi = {k: np.array([[decode(d[s]).vector.x, decode(d[s]).vector.y] for s in sorted(want)])
           for k, d in (("recorded", want), ("replayed", have))}
    differ = np.any(psi["recorded"] != psi["replayed"], axis=1)
    assert differ.sum() > len(want) // 2, differ.sum()  # psi adapts at another rate: the replay is not a copy
    poses = recorded[1]["/commanded_pose"], answers["/commanded_pose"]
    assert sum(poses[0][s] != poses[1][s] for s in poses[0]) > len(poses[0]) // 2


def test_timed_replay_keeps_the_recorded_order_and_its_rate(recorded, ros_processes, ros_client):
    mcap, _ = recorded
    records = list(iter_records(mcap, ["/wrench"], read_channels(mcap)))
    span_s = (records[-1].received_ns - records[0].received_ns) / 1e9
    got, subs = _collect(ros_client, ["/wrench"])
    replay = ros_processes.start_module("replay", "avic_sim.cli", "replay", str(mcap), "--topics", "/wrench",
                                        "--rate", "4", "--json")
    _spin_while(ros_client, replay.running, 60)
    _spin_while(ros_client, lambda: True, 0.2)
    assert replay.wait(5) == 0, replay.stderr()[-3000:]
    received = got["/wrench"]
    assert [d for _, d in received] == [r.data for r in records]  # every message, in file order, unchanged
    took = received[-1][0] - received[0][0]
    assert abs(took - span_s / 4) < 0.05 + 0.05 * span_s, (took, span_s)


def test_the_file_replay_out_writes_is_analysed_as_the_recorded_run(recorded, ros_processes, tmp_path, capsys):
    """`avic analyze` refused it: no avic_run record, and the replay's stats as avic_run_end. Now
    it carries the source's run records, the recorded bytes (stamps) in the recorded order, and
    gives the recorded run's metrics and recording status exactly."""
    from avic_sim.recording.reader import read_metadata

    mcap, _ = recorded
    out = tmp_path / "replayed.mcap"
    replay = ros_processes.start_module("replay", "avic_sim.cli", "replay", str(mcap), "--rate", "0", "--out",
                                        str(out), "--discovery-timeout", "0.5", "--json")
    assert replay.wait(60) == 0, replay.stderr()[-3000:]
    stats = json.loads(replay.stdout())
    assert stats["complete"] and stats["messages"] == sum(c.count for c in read_channels(mcap).values())
    source, replayed = read_metadata(mcap), read_metadata(out)
    for name in ("avic_run", "avic_run_end"):
        assert replayed[name] == source[name], name
    assert replayed["avic_replay"]["source"] == str(mcap)
    assert json.loads(replayed["avic_replay_end"]["stats"])["messages"] == stats["messages"]
    analyses = []
    for path in (mcap, out):
        assert cli.main(["analyze", "--json", str(path)]) == 0
        analyses.append(json.loads(capsys.readouterr().out))
    assert analyses[1] == analyses[0]
    assert analyses[0]["recording"]["complete"] and analyses[0]["scenario"] == "flat"


def test_an_unanswered_step_is_resent_then_the_replay_fails(recorded, ros_processes, ros_client):
    from geometry_msgs.msg import PoseStamped

    from avic_ros.env import free_domain_id

    mcap, _ = recorded
    args = ["replay", str(mcap), "--topics", "/wrench", "--wait-for", "/commanded_pose"]
    alone = ros_processes.start_module("alone", "avic_sim.cli", *args, "--discovery-timeout", "1",
                                       extra_env={"ROS_DOMAIN_ID": str(free_domain_id())})
    # A consumer that subscribes and publishes but never answers: step 0 goes out 1 + 2 times.
    got, _subs = _collect(ros_client, ["/wrench"])
    _mute = ros_client.node.create_publisher(PoseStamped, "/commanded_pose", 10)
    stuck = ros_processes.start_module("stuck", "avic_sim.cli", *args, "--resend-timeout", "0.1",
                                       "--max-resends", "2", "--settle", "0.3")
    _spin_while(ros_client, lambda: stuck.running() or alone.running(), 60)
    _spin_while(ros_client, lambda: True, 0.2)
    assert stuck.wait(5) == 1, stuck.stderr()
    assert "no answer on /commanded_pose to the step stamped 0.000000000 s after 2 resends" in stuck.stderr()
    first = next(iter_records(mcap, ["/wrench"], read_channels(mcap))).data
    assert [d for _, d in got["/wrench"]] == [first] * 3
    assert alone.wait(5) == 1, alone.stderr()
    assert "nothing publishes /commanded_pose (--wait-for) after 1 s" in alone.stderr()
