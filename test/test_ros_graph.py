"""The node suite as separate processes: lockstep run == batch run; bad input; bad parameters."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ros_processes import NODE_MODULES, REPO_ROOT



def start(group, exe, *params):
    args = ["--ros-args", "--params-file", str(REPO_ROOT / "config" / f"{exe}.yaml")]
    for p in params:
        args += ["-p", p]
    return group.start_module(exe, NODE_MODULES[exe], *args)


def flatten(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from flatten(v, prefix + k + ".")
        else:
            yield prefix + k, v


def compose(group, *nodes):
    """One control_chain process of (exe, params...) nodes, each with config/<exe>.yaml."""
    argv = []
    for exe, *params in nodes:
        argv += ["--node", exe, "--ros-args", "--params-file", str(REPO_ROOT / "config" / f"{exe}.yaml")]
        for p in params:
            argv += ["-p", p]
    return group.start_module("control_chain", "avic_bringup.control_chain", *argv)


@pytest.mark.parametrize("scenario,controller,ik,composed", [("flat", "avic", "dls-sa", False),
                                                             ("crack", "classical", "dls", False),
                                                             ("crack", "classical", "dls", True)],
                         ids=["flat", "crack", "crack-composed"])
def test_lockstep_run_equals_the_batch_run(ros_processes, tmp_path, scenario, controller, ik, composed):
    """Five processes, or (composed) one control_chain whose recorder takes the chain's messages
    from its bus: every step recorded, every message decoded by rosbags, the batch metrics."""
    duration = 2.0
    mcap = tmp_path / "run.mcap"
    common = [f"scenario:={scenario}", f"stop_after_s:={duration}"]
    nodes = [("recorder", *common, f"output:={mcap}", f"controller:={controller}", f"ik:={ik}"),
             ("ft_sensor_driver", *common),
             ("impedance_controller", *common, f"controller:={controller}"),
             ("ik_resolver", *common, f"ik:={ik}"),
             ("plant_sim", *common)]
    if composed:   # the recorder last, open before step 0: nothing to wait for
        procs = [compose(ros_processes, *nodes[1:4], (*nodes[4], 'wait_ready:=[""]'),
                         (*nodes[0], "lockstep_queue:=500"))]
    else:
        procs = [start(ros_processes, *node) for node in nodes]
    for p in reversed(procs):  # plant first: it ends the run
        assert p.wait(120) == 0, f"{p.name} failed:\n{p.stderr()[-2000:]}\n{p.stdout()[-2000:]}"

    import json

    from avic_sim.recording.reader import read_metadata
    missing = json.loads(read_metadata(mcap)["avic_run_end"]["steps_missing"])
    assert len(missing) == 9 and not any(missing.values()), missing  # every stamped topic, every step
    params = json.loads(read_metadata(mcap)["avic_run_end"]["nodes"])  # every node's parameters
    assert set(params) == {"plant_sim", "ft_sensor_driver", "impedance_controller", "ik_resolver"}, params
    assert params["impedance_controller"]["controller"] == controller and params["ik_resolver"]["ik"] == ik

    # independent readers: every message decodes, the counts are the recorder's
    from rosbags.highlevel import AnyReader

    from avic_sim.recording.reader import iter_messages
    counts = {t: c for t, c in json.loads(read_metadata(mcap)["avic_run_end"]["message_counts"]).items() if c}
    with AnyReader([mcap]) as reader:
        seen = {}
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            seen[conn.topic] = seen.get(conn.topic, 0) + 1
    assert seen == counts
    decoded = {}
    for m in iter_messages(mcap):
        decoded[m.topic] = decoded.get(m.topic, 0) + 1
    assert decoded == counts

    assert_batch_metrics(mcap, scenario, controller, ik, duration)


def assert_batch_metrics(mcap, scenario, controller, ik, duration):
    """The recording holds the whole run, and its metrics (what `avic analyze` prints) are the
    batch run's, to 1e-9."""
    from avic_control.scenario import load_scenario
    from avic_sim.recording.reader import read_metadata
    from avic_sim.recording.series import run_log_from_mcap
    from avic_sim.simulator import run, run_metrics

    log = run_log_from_mcap(mcap)
    assert read_metadata(mcap)["avic_run"]["stop_after_s"] == repr(duration)  # the end, known if never closed
    assert log.extra["recording"]["complete"] and log.extra["recording"]["expected_end_s"] == duration
    ros = run_metrics(log)
    batch = run_metrics(run(load_scenario(scenario), controller, ik, duration=duration, progress=False))
    fr, fb = dict(flatten(ros)), dict(flatten(batch))
    fr.pop("real_time_factor"), fb.pop("real_time_factor")
    assert fr.keys() == fb.keys()
    for key in fb:
        a, b = fr[key], fb[key]
        if isinstance(b, float):
            assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (key, a, b)
        elif isinstance(b, list):
            assert np.allclose(a, b, rtol=1e-9, atol=1e-12), (key, a, b)
        else:
            assert a == b, key


def test_a_wrench_stamped_ahead_of_the_clock_is_dropped_and_the_run_goes_on(ros_processes, ros_client, tmp_path):
    """Observed on fresh clones: one finite /wrench (base_link) stamped one step ahead of /clock,
    published while the graph ran, froze it for good (the controller stepped on it, then took
    the real step as old; plant_sim resent forever). Now it is logged and dropped. Stamped 20
    steps ahead here, the same case: this test sees /clock late when the host is loaded, and one
    step ahead of a late clock can be the current step. A second one stamped 1e9 s goes the same
    way. The recorder keeps both, as they came, and names the one that is no step of the run;
    the analysis leaves both out and names them: the run is complete, its metrics the batch's."""
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from avic_ros.messages import to_ns, wrench_stamped

    duration, ahead_ns = 0.5, 20_000_000
    mcap = tmp_path / "run.mcap"
    common = ["scenario:=flat", f"stop_after_s:={duration}"]
    intruder = ros_client.node.create_publisher(WrenchStamped, "/wrench", 10)
    sent = []

    def on_clock(msg):
        ns = to_ns(msg.clock)
        if not sent and ns >= 200_000_000:
            intruder.publish(wrench_stamped(ns + ahead_ns, [0.0] * 6))
            intruder.publish(wrench_stamped(10**18, [0.0] * 6))
            sent.append(ns)

    ros_client.node.create_subscription(Clock, "/clock", on_clock, 1)  # the newest only
    # plant_sim starts once it sees this subscriber too, i.e. once it has discovered this node
    ros_client.node.create_subscription(String, "/impedance_controller/mode", lambda m: None, 10)
    wait_for = '["/joint_states=3", "/ft_sensor/raw=2", "/wrench=3", "/commanded_pose=3", "/joint_command=2", ' \
               '"/impedance_controller/mode=2"]'
    procs = [start(ros_processes, "recorder", *common, f"output:={mcap}", "controller:=avic", "ik:=dls"),
             start(ros_processes, "ft_sensor_driver", *common),
             start(ros_processes, "impedance_controller", *common),
             start(ros_processes, "ik_resolver", *common)]
    deadline = time.monotonic() + 60
    while intruder.get_subscription_count() < 2 and time.monotonic() < deadline:  # controller, recorder
        _spin_for(ros_client, 0.1)
    procs.append(start(ros_processes, "plant_sim", *common, f"wait_for:={wait_for}"))
    deadline = time.monotonic() + 90
    while procs[-1].running() and time.monotonic() < deadline:
        ros_client.executor.spin_once(timeout_sec=0.05)
    assert sent and sent[0] + ahead_ns < duration * 1e9, f"sent at {sent}: this test saw /clock too late"
    for p in reversed(procs):
        assert p.wait(60) == 0, f"{p.name} failed:\n{p.stderr()[-2000:]}"
    assert f"dropped /wrench stamped {(sent[0] + ahead_ns) / 1e9:.6f} s: ahead of this node's clock" \
        in procs[2].stderr(), procs[2].stderr()[-2000:]
    assert f"{mcap}: stray messages recorded as they came, counted as no step (stamped for no step of the run): " \
        "/wrench 1 (stamped 1000000000.000000 s)" in procs[0].stderr(), procs[0].stderr()[-2000:]
    assert_batch_metrics(mcap, "flat", "avic", "dls", duration)  # the real step was taken, the intruders' not

    from avic_sim.recording.series import run_log_from_mcap
    status = run_log_from_mcap(mcap).extra["recording"]
    assert status["stray_messages"] == {"/wrench": 2} and status["stray_note"].endswith(
        f"/wrench 2 (stamped {(sent[0] + ahead_ns) / 1e9:.6f}, 1000000000.000000 s)"), status


def test_a_silent_node_fails_the_run_and_is_named(ros_processes, tmp_path):
    """Observed: an unanswered lockstep step made plant_sim resend every 0.2 s without limit. A
    controller that is alive but silent (SIGSTOP) now fails the run after max_resends resends,
    and the reason names it; the other nodes stop on /run_end."""
    import os
    import re
    import signal

    common = ["scenario:=flat", "stop_after_s:=10.0"]
    rec = start(ros_processes, "recorder", *common, f"output:={tmp_path / 'run.mcap'}")
    start(ros_processes, "ft_sensor_driver", *common)
    ctrl = start(ros_processes, "impedance_controller", *common)
    start(ros_processes, "ik_resolver", *common)
    plant = start(ros_processes, "plant_sim", *common, "max_resends:=5")
    rec.wait_for_output(r"ready to record", 60, stream="stderr")
    time.sleep(0.5)
    os.kill(ctrl.pid, signal.SIGSTOP)
    try:
        assert plant.wait(30) == 1, plant.stderr()[-2000:]
    finally:
        os.kill(ctrl.pid, signal.SIGCONT)
    # The stop may catch the controller inside one publication's DDS deliveries (seen once, in a
    # fresh-clone CI run): plant_sim got that /commanded_pose, ik_resolver never did (the writer
    # stopped before its sample reached that reader, and a stopped writer repairs nothing), and
    # plant_sim rightly names the first answer it did not see: ik_resolver's /joint_command.
    silent = (r"no /commanded_pose stamped [\d.]+ s after the /wrench \(newest [\d.]+ s\): impedance_controller",
              r"no /joint_command stamped [\d.]+ s after the /commanded_pose \(newest [\d.]+ s\): ik_resolver")
    found = re.search(r"plant_sim: error: StepUnanswered: step \d+ \([\d.]+ s\) unanswered after 5 resends \(1 s\): "
                      rf"({silent[0]}|{silent[1]}) went silent$", plant.stderr(), re.M)
    assert found, plant.stderr()[-2000:]
    named = found.group(1).rsplit(": ", 1)[1]
    # /run_end: the other nodes stop on their own (exit 0), the recorder with the reason in the file
    # (not the stopped controller: it was not running when /run_end came, and plant_sim is gone)
    from avic_sim.recording.reader import read_metadata

    for p in ros_processes.processes[:-1]:
        if p is not ctrl:
            assert p.wait(10) == 0, f"{p.name}:\n{p.stderr()[-2000:]}"
    reason = read_metadata(tmp_path / "run.mcap")["avic_run_end"]["run_failed"]
    assert reason.startswith("plant_sim: step ") and reason.endswith(f"{named} went silent"), reason


def _client_pubsub(ros_client):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    node = ros_client.node
    got = {"mode": [], "diag": []}
    node.create_subscription(String, "/impedance_controller/mode", lambda m: got["mode"].append(m.data), 10)
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: got["diag"].extend((s.level, s.message) for s in m.status), 10)
    return node.create_publisher(WrenchStamped, "/wrench", 10), node.create_publisher(Clock, "/clock", 10), got


def _spin_for(ros_client, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ros_client.executor.spin_once(timeout_sec=0.02)


def _delivered(publisher) -> None:
    """Until the node under test has the message (acknowledged): what it is sent next reaches its
    executor after it. A fixed pause was not enough under load: /wrench got there before the
    /clock sent 50 ms earlier and was dropped as ahead of the clock."""
    from rclpy.duration import Duration

    assert publisher.wait_for_all_acked(Duration(seconds=5.0)), publisher.topic_name


def test_controller_holds_on_nan_and_stale_wrench_and_resumes(ros_processes, ros_client):
    from rosgraph_msgs.msg import Clock

    from avic_ros.messages import to_time, wrench_stamped

    ctrl = start(ros_processes, "impedance_controller", "stop_after_s:=-1.0")
    pub, clock, got = _client_pubsub(ros_client)
    node = ros_client.node
    matched = lambda: min(pub.get_subscription_count(), clock.get_subscription_count(),  # noqa: E731
                          node.count_publishers("/impedance_controller/mode"), node.count_publishers("/diagnostics"))
    deadline = time.monotonic() + 30
    while matched() < 1 and time.monotonic() < deadline:
        _spin_for(ros_client, 0.1)
    assert pub.get_subscription_count() == 1 and clock.get_subscription_count() == 1, ctrl.stderr()
    assert matched() >= 1, ctrl.stderr()

    def send(ns, fx, now_ns=None):
        """One step: /clock, then the /wrench, then until the controller has answered it (its
        /mode): a starved controller took the three /clock messages queued ahead of the first
        /wrench (CI: every step then 'hold', the first as 0.9 s old)."""
        answered = len(got["mode"]) + 1
        clock.publish(Clock(clock=to_time(now_ns if now_ns is not None else ns)))
        _delivered(clock)
        pub.publish(wrench_stamped(ns, [-fx, 0, 0, 0, 0, 0]))
        deadline = time.monotonic() + 10
        while len(got["mode"]) < answered and time.monotonic() < deadline:
            _spin_for(ros_client, 0.02)

    send(0, 10.0)
    send(1_000_000, float("nan"))
    send(2_000_000, 10.0, now_ns=900_000_000)   # 0.9 s old on the node's clock
    send(900_000_000, 10.0)
    _spin_for(ros_client, 0.5)
    assert got["mode"][:4] == ["contact", "hold", "hold", "contact"], got
    messages = [m for level, m in got["diag"]]
    assert any("non-finite" in m for m in messages) and any("old" in m for m in messages), messages
    assert any("resumed" in m for m in messages), messages


def test_invalid_parameters_stop_the_node_at_start_with_a_clear_message(ros_processes):
    # the rate's nodes first, all at once: gamma 0.6 is unstable at 500 Hz too (limit recomputed for
    # 2 ms: 0.5459; at 1 kHz it is 0.1874), 300 Hz has no whole-ns period, 250 Hz is below the F/T
    # filter's 2 x 200 Hz
    at_500 = start(ros_processes, "impedance_controller", "gamma:=[0.6, 0.6]", "rate_hz:=500.0")
    odd_rate = start(ros_processes, "plant_sim", "rate_hz:=300.0")
    nyquist = start(ros_processes, "ft_sensor_driver", "rate_hz:=250.0")
    assert at_500.wait(60) == 2 and "unstable" in at_500.stderr(), at_500.stderr()
    assert "its actual limit is gamma < 0.5459" in at_500.stderr(), at_500.stderr()
    assert odd_rate.wait(60) == 2
    assert "invalid parameter 'rate_hz' = 300.0: rate 300 Hz: its period 3,333,333.333 ns is not a whole " \
        "number of ns" in odd_rate.stderr(), odd_rate.stderr()
    assert nyquist.wait(60) == 2
    assert "sensor.cutoff_hz: must be below the Nyquist frequency 125 Hz" in nyquist.stderr(), nyquist.stderr()
    unstable = start(ros_processes, "impedance_controller", "gamma:=[5.0, 5.0]")
    assert unstable.wait(60) == 2
    err = unstable.stderr()
    assert "gamma" in err and "unstable" in err and "eq. 51" in err, err
    unknown = start(ros_processes, "plant_sim", "scenario:=no_such_scenario")
    assert unknown.wait(60) == 2
    assert "scenario" in unknown.stderr() and "no_such_scenario" in unknown.stderr()
    bad_ik = start(ros_processes, "ik_resolver", "ik:=newton")
    assert bad_ik.wait(60) == 2 and "ik" in bad_ik.stderr()
    too_long = start(ros_processes, "plant_sim", "stop_after_s:=30.0")  # flat's path ends at 14.375 s
    assert too_long.wait(60) == 2
    assert "invalid parameter 'stop_after_s' = 30.0: 30 s is past flat's longest meaningful run, 14.375 s" \
        in too_long.stderr(), too_long.stderr()


def test_runtime_parameter_changes_are_validated(ros_processes, ros_client):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    ctrl = start(ros_processes, "impedance_controller", "stop_after_s:=-1.0")
    client = AsyncParameterClient(ros_client.node, "impedance_controller")
    assert client.wait_for_services(timeout_sec=30.0), ctrl.stderr()

    def set_one(name, value):
        return ros_client.spin_until(client.set_parameters([Parameter(name, value=value)]), 30.0).results[0]

    refused = set_one("gamma", [2.0, 2.0])
    assert not refused.successful and "unstable" in refused.reason and "eq. 51" in refused.reason, refused.reason
    assert not set_one("B", [260.0]).successful
    assert set_one("gamma", [0.03, 0.03]).successful
    assert set_one("desired_force_N", 15.0).successful
    assert not set_one("force_limit_N", -1.0).successful


def test_ik_holds_on_stale_joint_states(ros_processes, ros_client):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from avic_ros.messages import joint_state, pose_stamped, to_time

    start(ros_processes, "ik_resolver", "stop_after_s:=-1.0")
    node = ros_client.node
    cmds, diag = [], []
    node.create_subscription(JointState, "/joint_command", lambda m: cmds.append(list(m.position)), 10)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.extend(s.message for s in m.status), 10)
    js = node.create_publisher(JointState, "/joint_states", 10)
    pose = node.create_publisher(PoseStamped, "/commanded_pose", 10)
    clock = node.create_publisher(Clock, "/clock", 10)
    deadline = time.monotonic() + 30
    while min(p.get_subscription_count() for p in (js, pose, clock)) < 1 and time.monotonic() < deadline:
        _spin_for(ros_client, 0.1)
    q0 = [-0.85, 2.16, 0.39]
    js.publish(joint_state(0, q0))
    _delivered(js)
    pose.publish(pose_stamped(0, [0.165, 0.17]))
    _spin_for(ros_client, 0.3)
    clock.publish(Clock(clock=to_time(200_000_000)))
    _delivered(clock)
    pose.publish(pose_stamped(200_000_000, [0.166, 0.17]))  # the newest joint state is 0.2 s old
    _spin_for(ros_client, 0.5)
    assert len(cmds) == 2, cmds
    assert cmds[1] == cmds[0]  # held
    assert any("older than max_age_s" in m for m in diag), diag


def test_free_run_steps_on_the_wall_clock_and_counts_deadline_misses(ros_processes, tmp_path):
    import json

    common = ["scenario:=flat", "stop_after_s:=0.5"]
    for exe in ("recorder", "ft_sensor_driver", "impedance_controller", "ik_resolver"):
        start(ros_processes, exe, *common, *([f"output:={tmp_path / 'run.mcap'}"] if exe == "recorder" else []))
    plant = start(ros_processes, "plant_sim", *common, "lockstep:=false")
    assert plant.wait(120) == 0, plant.stderr()[-2000:]
    summary = json.loads(plant.stderr().rsplit("done: ", 1)[1].splitlines()[0])
    # exactly the run's steps (no stepping after the last one), on the wall clock, misses counted
    assert summary["mode"] == "free-run" and summary["steps"] == 501, summary
    assert 0 <= summary["deadline_misses"] <= 500 and summary["wall_time_s"] > 0.45, summary
    # the periods of the grid without a step: the steps after the first and those fill the run's wall time
    period_s = 0.001
    assert abs(500 + summary["periods_skipped"] - summary["wall_time_s"] / period_s) <= 1.5, summary


def test_recorder_closes_the_file_with_its_summary_on_sigterm(ros_processes, tmp_path):
    import signal

    from avic_sim.recording.reader import is_complete, read_metadata

    mcap = tmp_path / "run.mcap"
    rec = start(ros_processes, "recorder", "stop_after_s:=-1.0", f"output:={mcap}")
    deadline = time.monotonic() + 30
    while not mcap.exists() and time.monotonic() < deadline:  # the writer opens it once the node is up
        time.sleep(0.05)
    time.sleep(0.5)
    rec.signal(signal.SIGTERM)
    assert rec.wait(30) == 0, rec.stderr()[-2000:]
    assert is_complete(mcap)
    assert "message_counts" in read_metadata(mcap)["avic_run_end"]
    assert read_metadata(mcap)["avic_run"]["scenario"] == "flat"


def test_the_recorders_idle_clock_starts_at_the_runs_first_step(ros_processes, ros_client, tmp_path):
    """Ready, then 1.5 s with no step (run_hw.sh steps servo_bridge through its lifecycle after the
    recorder is up: CI took 5.6 s there, and the recorder, idle since ready, closed the file
    before the run began); idle_timeout_s 0.5 counts from the first step: the run is recorded to
    its last step and the file closed as complete."""
    import json

    from rclpy.qos import QoSDurabilityPolicy, QoSProfile
    from std_msgs.msg import Bool

    from avic_ros.messages import joint_state, message_class, pose_stamped, wrench_stamped
    from avic_ros.topics import TOPICS
    from avic_sim.recording.reader import read_metadata

    mcap = tmp_path / "run.mcap"
    rec = start(ros_processes, "recorder", f"output:={mcap}", "stop_after_s:=0.003", "idle_timeout_s:=0.5",
                "ready_on:=matched", "use_sim_time:=false", "markers_hz:=0.0")
    node = ros_client.node
    pubs = {topic: node.create_publisher(message_class(type_name), topic, 10) for topic, type_name in TOPICS.items()}
    ready = []
    node.create_subscription(Bool, "/recorder/ready", lambda m: ready.append(m.data),
                             QoSProfile(depth=1, durability=QoSDurabilityPolicy.TRANSIENT_LOCAL))
    deadline = time.monotonic() + 30
    while not (ready and all(p.get_subscription_count() for p in pubs.values())) and time.monotonic() < deadline:
        _spin_for(ros_client, 0.05)
    assert ready == [True], rec.stderr()[-2000:]
    _spin_for(ros_client, 1.5)                       # three idle timeouts before the first step
    assert rec.running(), rec.stderr()[-2000:]
    for k in range(4):                               # steps 0..3 ms: the run of stop_after_s 0.003
        ns = k * 1_000_000
        pubs["/joint_states"].publish(joint_state(ns, [0.1, 0.2, 0.3]))
        pubs["/wrench"].publish(wrench_stamped(ns, [0.0] * 6))
        pubs["/commanded_pose"].publish(pose_stamped(ns, [0.165, 0.17]))
        pubs["/joint_command"].publish(joint_state(ns, [0.1, 0.2, 0.3]))
        _spin_for(ros_client, 0.02)
    assert rec.wait(30) == 0, rec.stderr()[-2000:]
    assert "no message for" not in rec.stderr(), rec.stderr()[-2000:]
    counts = json.loads(read_metadata(mcap)["avic_run_end"]["message_counts"])
    assert all(counts[t] == 4 for t in ("/joint_states", "/wrench", "/commanded_pose", "/joint_command")), counts
