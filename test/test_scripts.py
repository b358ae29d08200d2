"""scripts/run_sim.sh end to end: the README's main job, its --json contract and Ctrl-C."""
import ast
import json
import math
import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest
from ros_processes import REPO_ROOT

SCRIPT = str(REPO_ROOT / "scripts" / "run_sim.sh")
HW_SCRIPT = str(REPO_ROOT / "scripts" / "run_hw.sh")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purpose
        return f.read().split(") ")[1][0] != "Z"


@pytest.mark.parametrize("composed,live", [(False, False), (True, False), (False, True), (True, True)],
                         ids=["processes", "composed", "live", "composed-live"])
def test_run_sim_json_is_the_batch_metrics(ros_processes, tmp_path, composed, live):
    """Five processes, or (--composed) one control_chain process with the five nodes (in-process
    delivery between them; the recorder fed by the chain's bus, no recorder process), or (--live)
    the five with live_view watching at the full graph rate of 1 kHz, or the chain sending it the
    per-step topics at VIEWER_HZ (composed-live): the batch run's metrics, to 1e-9; every step
    recorded; the viewer served /markers built from what it got."""
    from avic_control.scenario import load_scenario
    from avic_sim.recording.reader import read_metadata
    from avic_sim.simulator import run, run_metrics

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "crack", "--controller", "classical", "--duration",
                                             "0.5", "--json", "--out", str(out), *(["--composed"] if composed else []),
                                             *(["--live"] if live else [])],
                                 extra_env={"AVIC_LIVE_PORT": "0"})   # 0: a free port
    assert script.wait(180) == 0, script.stderr()[-3000:]
    metrics = json.loads(script.stdout())  # stdout holds only the JSON (logs on stderr)
    batch = json.loads(json.dumps(run_metrics(run(load_scenario("crack"), "classical", "dls", duration=0.5,
                                                  progress=False))))
    metrics.pop("real_time_factor"), batch.pop("real_time_factor")
    assert metrics.pop("recording")["complete"]  # avic analyze: every step of the run is in the file
    assert metrics.keys() == batch.keys() and metrics["controller"] == "classical"
    assert math.isclose(metrics["force"]["rms_error_N"], batch["force"]["rms_error_N"], rel_tol=1e-9)
    assert math.isclose(metrics["manipulability"]["mean"], batch["manipulability"]["mean"], rel_tol=1e-9)
    assert (out / "run.mcap").is_file()
    err = script.stderr()   # what it did, relayed from the nodes' logs, whichever process runs them
    assert re.search(r"^plant_sim: simulated 0\.500 / 0\.500 s \(100 %\), \d+\.\d+x real time$", err, re.M), err
    assert re.search(rf"^recorder: recording closed: {out}/run\.mcap, \d+ messages, no step missing$", err, re.M), err
    started = re.findall(r"started (\w+) \(pid (\d+)\)", script.stderr())
    assert [name for name, _ in started] == ([*(["live_view"] if live else []), "control_chain"] if composed else
                                             ["recorder", *(["live_view"] if live else []), "ft_sensor_driver",
                                              "impedance_controller", "ik_resolver", "plant_sim"])
    if composed:   # the chain's recorder wrote the file: every node's parameters, its queue took everything
        assert "[recorder]: wrote " in (out / "control_chain.log").read_text() and not (out / "recorder.log").exists()
        end = read_metadata(out / "run.mcap")["avic_run_end"]
        assert json.loads(end["queue_overflow"]) == {}
        assert sorted(json.loads(end["nodes"])) == ["ft_sensor_driver", "ik_resolver", "impedance_controller",
                                                   "plant_sim"]
        # on the run's clock (recording.run_clock): each /wrench logged at its stamp, the wall clock of
        # its publish the publish time
        from avic_sim.recording.reader import iter_messages
        wrench = [(m.log_time_ns, m.message.header.stamp.sec * 10**9 + m.message.header.stamp.nanosec,
                   m.publish_time_ns) for m in iter_messages(out / "run.mcap", ["/wrench"])]
        assert wrench and all(log == stamp and wall > 1.6e18 for log, stamp, wall in wrench)
    if live:   # it served the run and ended with it, on its own
        log = (out / "live_view.log").read_text()
        assert re.search(r"serving ws://127\.0\.0\.1:\d+", log), log[-2000:]
        sent = ast.literal_eval(re.search(r"sent \d+ messages: (\{.*\})", log).group(1))
        assert 1 <= sent["/wrench"] <= 51 and sent["/markers"] >= 1, sent   # 100 Hz of a 0.5 s run
        assert "stopped live_view" not in script.stderr()
    assert not any(_alive(int(pid)) for _, pid in started)


def test_run_sim_at_250_hz_is_the_batch_run_at_250_hz(ros_processes, tmp_path):
    """--rate and --set reach every node (rate_hz, set) and the recording: the metrics are those of
    `avic sim --rate 250 --set sensor.cutoff_hz=100.0` (the F/T filter below the 125 Hz Nyquist)."""
    from avic_control.scenario import load_scenario, rate_override
    from avic_sim.simulator import run, run_metrics

    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--rate", "250", "--set", "sensor.cutoff_hz=100.0",
                                             "--duration", "1", "--json", "--out", str(tmp_path / "run")])
    assert script.wait(180) == 0, script.stderr()[-3000:]
    metrics = json.loads(script.stdout())
    scenario = load_scenario("flat", {"sensor.cutoff_hz": 100.0, **rate_override(250)})
    batch = json.loads(json.dumps(run_metrics(run(scenario, "avic", "dls", duration=1.0, progress=False))))
    assert metrics["control_period_s"] == batch["control_period_s"] == 0.004
    assert metrics["recording"]["complete"]
    for section, key in (("force", "rms_error_N"), ("force", "max_N"), ("manipulability", "mean")):
        assert math.isclose(metrics[section][key], batch[section][key], rel_tol=1e-9), (section, key)


def test_run_sim_says_what_it_is_doing_from_the_start_to_the_figures(ros_processes, tmp_path):
    """Observed: `run_sim.sh flat --duration 1` printed `graph: started plant_sim (pid ..)`, then
    nothing for 20 s until the metrics. Now every phase says so on stderr, the nodes' lines relayed
    from their logs: each node ready, the graph complete, the recorder ready, the run's progress about
    once a second (at least one line per whole second the run took, bar one, and its last line
    once), the recording closed, the metrics computed, the figures drawn."""
    from avic_sim.recording.reader import iter_raw_messages

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--duration", "0.3", "--out", str(out)])
    assert script.wait(180) == 0, script.stderr()[-3000:]
    err = script.stderr()
    assert "run_sim.sh: starting 5 nodes in 5 processes; each says when it is ready" in err
    ready = re.findall(r"^(\w+): ready, (\d+\.\d) s after its process started$", err, re.M)
    assert sorted(name for name, _ in ready) == sorted(_started(script)), err
    assert "plant_sim: graph complete; running flat for 301 steps (lockstep), step 0 held until /recorder/ready\n" in err
    assert re.search(r"^recorder: 11 topics received, parameters of 4 nodes: ready to record", err, re.M), err
    progress = re.findall(r"^plant_sim: simulated (\d+\.\d+) / 0\.300 s \((\d+) %\), (\d+\.\d+)x real time$",
                          err, re.M)
    done = [float(s) for s, _, _ in progress]
    assert done == sorted(done) and done.count(0.3) == 1 and done[-1] == 0.3, progress
    wall = json.loads((out / "plant_sim.log").read_text().rsplit("done: ", 1)[1].splitlines()[0])["wall_time_s"]
    assert len(progress) >= int(wall), (wall, progress)   # int(wall) - 1 a second, and the last
    messages = len(list(iter_raw_messages(out / "run.mcap")))
    assert f"recorder: recording closed: {out}/run.mcap, {messages} messages, no step missing\n" in err
    lines = err.splitlines()
    at = [lines.index(line) for line in ("run_sim.sh: analysing the recording (avic analyze)",
                                         f"avic analyze: reading {out}/run.mcap", "avic analyze: computing the metrics",
                                         f"avic analyze: drawing the figures into {out}")]
    assert at == sorted(at), lines[-12:]
    assert (out / "force.png").is_file()


def _started(script) -> dict:
    return {name: int(pid) for name, pid in re.findall(r"started (\w+) \(pid (\d+)\)", script.stderr())}


RUNNING = {SCRIPT: ("recorder.log", "ready to record"), HW_SCRIPT: ("servo_bridge.log", "running (lockstep)")}
"""The line in a node's log that says the script's graph is running: the recorder has had every
topic (run_sim.sh), the bridge steps the drives (run_hw.sh --emulate: lockstep)."""
OWNER = {SCRIPT: "plant_sim", HW_SCRIPT: "servo_bridge"}


def _running(ros_processes, out, script, *args):
    """The script started on scenario flat in its own session, as a terminal starts it (RosProcessGroup:
    start_new_session), once its graph runs: every node is spinning, its signal handlers set."""
    argv = ["bash", script, "flat", *args, "--out", str(out)]
    process = ros_processes.start(Path(script).stem, argv)
    log, line = RUNNING[script]
    deadline = time.monotonic() + 180
    while not ((out / log).exists() and line in (out / log).read_text()):
        assert time.monotonic() < deadline and process.running(), process.stderr()[-3000:]
        time.sleep(0.1)
    time.sleep(1.0)
    return process


def _stopped(err: str) -> list[str]:
    """The nodes of the `graph: stopped ...` line, without the avic_lifecycle clients (the second may
    still be waiting for its answer when the graph runs)."""
    line = re.search(r"^graph: stopped (.*)$", err, re.M)
    assert line, err[-3000:]
    return [node for node in line.group(1).split(", ") if not node.startswith("avic_lifecycle ")]


def _assert_the_recording_closed(mcap):
    from avic_sim.recording.reader import is_complete, iter_raw_messages, read_metadata

    assert is_complete(mcap)   # its footer: the recorder closed it
    assert {"avic_run", "avic_run_end"} <= read_metadata(mcap).keys()
    assert any(channel.topic == "/joint_states" for _, channel, _ in iter_raw_messages(mcap))


@pytest.mark.parametrize("script", [[SCRIPT], [HW_SCRIPT, "--emulate"]], ids=["run_sim", "run_hw"])
def test_a_terminals_ctrl_c_stops_every_node_by_pid_and_closes_the_recording(ros_processes, tmp_path, script):
    """Observed: a terminal's Ctrl-C (SIGINT to the whole foreground process group) made run_sim.sh
    and run_hw.sh exit 130 at once: no `graph: stopped`, no SIGKILL fallback, the nodes still running
    after the script had returned. Its trap ended at its first command substitution (a bare `return`
    inside a trap gives the status from before it: 130, the `sleep` the SIGINT had killed; with
    errexit). Now every node is named as stopped, ended by PID, and the recording is closed."""
    out = tmp_path / "run"
    process = _running(ros_processes, out, *script)
    started = _started(process)
    assert OWNER[script[0]] in started
    os.killpg(os.getpgid(process.pid), signal.SIGINT)   # what the terminal sends: the script and every node
    assert process.wait(120) == 130, process.stderr()[-3000:]
    err = process.stderr()
    pids = [int(pid) for pid in re.findall(r"started \w+ \(pid (\d+)\)", err)]
    assert not [pid for pid in pids if _alive(pid)], err[-3000:]
    assert _stopped(err) == [f"{name} (pid {pid})" for name, pid in started.items() if name != "avic_lifecycle"]
    assert f"{Path(script[0]).name}: SIGINT: stopping" in err
    _assert_the_recording_closed(out / "run.mcap")
    assert f"{Path(script[0]).name}: the run up to the stop is in {out}/run.mcap; its metrics and figures: " in err
    assert re.search(r"^recorder: recording closed: .*, the run stopped at \d+\.\d{3} s of 10\.000 s \(SIGINT\): ", err,
                     re.M), err[-3000:]
    assert _stopped_run_notes(out / "run.mcap")[0].startswith("the run was stopped (SIGINT): its last step is at ")


def _stopped_run_notes(mcap) -> list[str]:
    """recording_status notes of a run stopped before its end (run_log_from_mcap, as avic analyze)."""
    from avic_sim.recording.series import run_log_from_mcap

    status = run_log_from_mcap(mcap).extra["recording"]
    assert not status["complete"], status
    return status["notes"]


def test_a_ctrl_c_stops_a_composed_lockstep_run_where_it_is(ros_processes, tmp_path):
    """Seen: Ctrl-C to `run_sim.sh --composed` ran the simulation on to its end, its progress line
    only at 100 %: in lockstep one pump of the chain's bus delivered the whole run, and the
    executor's spin did not end at its timeout while the deliveries kept coming
    (rclpy_workarounds). Now the run stops at the step it is at, its recording says so, and no
    step before it is missing."""
    out = tmp_path / "run"
    process = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--composed", "--duration", "14",
                                              "--out", str(out)])
    deadline = time.monotonic() + 180
    while "[plant_sim.progress]: simulated" not in ((out / "control_chain.log").read_text()
                                                    if (out / "control_chain.log").exists() else ""):
        assert time.monotonic() < deadline and process.running(), process.stderr()[-3000:]
        time.sleep(0.05)
    os.killpg(os.getpgid(process.pid), signal.SIGINT)
    assert process.wait(120) == 130, process.stderr()[-3000:]
    err = process.stderr()
    closed = re.search(r"^recorder: recording closed: .*, the run stopped at (\d+\.\d{3}) s of 14\.000 s \(SIGINT\): "
                       r"no step missing up to there$", err, re.M)
    assert closed and float(closed.group(1)) < 13.5, err[-3000:]
    notes = _stopped_run_notes(out / "run.mcap")     # no "the recorder missed steps"
    assert len(notes) == 1, notes
    last = re.fullmatch(r"the run was stopped \(SIGINT\): its last step is at (\d+\.\d{3}) s of 14\.000 s "
                        r"\(\d+ of 14001 steps\)", notes[0])
    assert last and abs(float(last.group(1)) - float(closed.group(1))) <= 0.001, notes   # its last /wrench


def test_a_second_ctrl_c_during_the_clean_up_does_not_cut_it_short(ros_processes, tmp_path):
    """A node that does not end on SIGTERM (ik_resolver, SIGSTOPped here) keeps the clean-up waiting
    its grace, AVIC_STOP_GRACE_S; a second Ctrl-C meanwhile changes nothing: the node gets SIGKILL
    after the grace, the others end on their SIGTERM, the recording is closed, exit 130."""
    out = tmp_path / "run"
    process = _running(ros_processes, out, SCRIPT)
    started = _started(process)
    os.kill(started["ik_resolver"], signal.SIGSTOP)
    try:
        os.killpg(os.getpgid(process.pid), signal.SIGINT)
        process.wait_for_output(r"^graph: stopped ", 60.0, stream="stderr")
        assert "still running" not in process.stderr()   # within the grace: the SIGKILL is still to come
        os.killpg(os.getpgid(process.pid), signal.SIGINT)
        assert process.wait(120) == 130, process.stderr()[-3000:]
        left = [pid for pid in started.values() if _alive(pid)]
    finally:   # if the script did not end it, it is not left stopped on the host
        if _alive(started["ik_resolver"]):
            os.kill(started["ik_resolver"], signal.SIGKILL)
    assert not left
    err = process.stderr()
    assert "run_sim.sh: SIGINT: stopping the nodes (SIGKILL for any left 15 s after its SIGTERM; another Ctrl-C " \
           "is ignored)" in err
    assert _stopped(err) == [f"{name} (pid {pid})" for name, pid in started.items()]
    assert f"graph: ik_resolver (pid {started['ik_resolver']}) still running 15 s after SIGTERM: SIGKILL" in err
    assert err.count("SIGINT: stopping") == 1   # the second one was not acted on
    _assert_the_recording_closed(out / "run.mcap")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_to_the_script_alone_stops_every_node(ros_processes, tmp_path, signum):
    """A SIGINT or SIGTERM to the script alone (a supervisor: `timeout`, systemd, a CI runner):
    every node stopped by PID, the recording closed; exit 128 + the signal, as a shell reports a
    command that signal ended (SIGTERM gave 130, a Ctrl-C's, before)."""
    out = tmp_path / "run"
    process = _running(ros_processes, out, SCRIPT)
    started = _started(process)
    assert len(started) == 5 and all(map(_alive, started.values()))
    process.signal(signum)
    assert process.wait(120) == 128 + signum, process.stderr()[-2000:]
    assert _stopped(process.stderr()) == [f"{name} (pid {pid})" for name, pid in started.items()]
    assert not [pid for pid in started.values() if _alive(pid)]
    _assert_the_recording_closed(out / "run.mcap")


@pytest.mark.parametrize("kind", ["missing", "missing directory", "directory", "unreadable"])
def test_a_params_file_that_cannot_be_read_exits_2_before_anything_starts(ros_processes, tmp_path, kind):
    """Observed: `run_hw.sh --params-file MISSING.yaml` started the graph, which then failed blaming
    a node. The file is checked with the arguments: one line naming it, exit 2, nothing started."""
    path, reason = {"missing": (tmp_path / "MISSING.yaml", "no such file"),
                    "missing directory": (tmp_path / "nowhere" / "extra.yaml", "no such file"),
                    "directory": (tmp_path, "a directory, not a file"),
                    "unreadable": (tmp_path / "locked.yaml", "cannot read it (permission denied)")}[kind]
    if kind == "unreadable":
        if os.geteuid() == 0:
            pytest.skip("root reads every file")
        path.write_text("{}\n")
        path.chmod(0)
    process = ros_processes.start("run_hw", ["bash", HW_SCRIPT, "flat", "--emulate", "--params-file", str(path),
                                             "--out", str(tmp_path / "run")])
    assert process.wait(120) == 2, process.stderr()[-3000:]
    assert process.stderr() == f"run_hw.sh: --params-file {path}: {reason}\n"
    assert not (tmp_path / "run").exists()


def test_bad_arguments_exit_2_with_the_reason():
    import subprocess

    for args, reason in ((["--duration", "abc"], "--duration must be a number"),
                         (["--controller", "pid"], "--controller avic|classical"),
                         (["--bogus"], "unknown option --bogus"),
                         (["--duration"], "run_sim.sh: --duration needs a value"),   # was `$2: unbound variable`, 1
                         (["--rate", "fast"], "run_sim.sh: --rate must be a number of Hz, got 'fast'"),
                         (["--rate", "300"], "run_sim.sh: rate 300 Hz: its period 3,333,333.333 ns"),
                         (["--rate", "250"], "sensor.cutoff_hz: must be below the Nyquist frequency 125 Hz"),
                         (["--set", "no_such_key=1"], "no_such_key"),
                         (["--set", 'sensor.cutoff_hz="1'], "the value is not YAML")):
        done = subprocess.run(["bash", SCRIPT, "flat", *args], capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and reason in done.stderr, (args, done.stderr)
    done = subprocess.run(["bash", HW_SCRIPT, "flat", "--emulate", "--profile"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "run_hw.sh: --profile needs a value" in done.stderr, done.stderr
    done = subprocess.run(["bash", HW_SCRIPT, "flat", "--emulate", "--rate", "300"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "run_hw.sh: rate 300 Hz: its period" in done.stderr, done.stderr


@pytest.mark.parametrize("script", [[SCRIPT], [HW_SCRIPT, "--emulate"]], ids=["run_sim", "run_hw"])
@pytest.mark.parametrize("duration, reason", [
    ("1e9", "--duration: 1e+09 s is past flat's longest meaningful run, 14.375 s (where its path leaves the "
            "arm's reach, 0.574 m)"),
    ("14.4", "--duration: 14.4 s is past flat's longest meaningful run, 14.375 s"),
    ("inf", "--duration: must be a finite number of seconds > 0 (0: the scenario's duration_s, 10 s), got inf"),
    ("nan", "got nan"),
    ("-1", "got -1.0"),
])
def test_a_duration_past_the_path_or_not_finite_exits_2_before_starting_anything(script, duration, reason):
    import subprocess

    done = subprocess.run(["bash", script[0], "flat", "--duration", duration, *script[1:]], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and reason in done.stderr, done.stderr
    assert "graph:" not in done.stderr  # refused before the ROS environment and any process


def test_the_scripts_python_helpers_import_their_own_checkout_from_any_directory(tmp_path):
    """`python -` and `python -m` put the working directory first on sys.path: run from another
    checkout, the helpers imported its avic_control (graph.sh, run_hw.sh: python -P)."""
    import subprocess

    decoy = tmp_path / "avic_control"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the avic_control of the working directory')\n")
    for script in ([SCRIPT], [HW_SCRIPT, "--emulate"]):
        done = subprocess.run(["bash", script[0], "flat", "--duration", "inf", *script[1:]], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and "must be a finite number of seconds" in done.stderr, done.stderr


def test_duration_zero_is_the_scenario_duration_in_the_scripts():
    """run_sim.sh and run_hw.sh pass avic_duration's value as every node's stop_after_s."""
    import subprocess

    done = subprocess.run(["bash", "-c", f"source {REPO_ROOT}/scripts/graph.sh && avic_duration flat 0 "
                           "&& avic_duration slope 0 && avic_duration flat 14.375 && avic_duration flat 1"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["10.000000000", "10.000000000", "14.375000000", "1.000000000"]


def test_a_node_killed_mid_run_is_named_and_its_peers_reported_stopped(ros_processes, tmp_path):
    """Observed: kill -9 of ik_resolver during run_sim.sh made the script print `recorder failed`,
    `ft_sensor_driver failed` and `impedance_controller failed` for nodes that were alive until it
    stopped them. It names the node that failed first; the others are reported as stopped."""
    from avic_sim.recording.reader import is_complete

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--out", str(out)])
    script.wait_for_output(r"started plant_sim \(pid \d+\)", 60.0, stream="stderr")
    deadline = time.monotonic() + 60
    log = out / "recorder.log"   # the background shell that starts the recorder creates it: maybe not yet
    while not (log.exists() and "ready to record" in log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # running
    pids = _started(script)
    os.kill(pids["ik_resolver"], signal.SIGKILL)
    assert script.wait(60) == 1, script.stderr()[-3000:]
    err = script.stderr()
    ik = f"ik_resolver (pid {pids['ik_resolver']})"
    assert f"graph: {ik} failed first: killed by SIGKILL" in err, err[-3000:]
    assert re.findall(r"^graph: (.*) failed", err, re.M) == [ik]
    assert re.search(r"^graph: stopped (.*)$", err, re.M).group(1) == ", ".join(
        f"{name} (pid {pids[name]})" for name in ("recorder", "ft_sensor_driver", "impedance_controller", "plant_sim"))
    assert err.splitlines()[-1] == f"run_sim.sh: the run failed: {ik}: killed by SIGKILL; logs in {out}"
    assert is_complete(out / "run.mcap")  # the recorder, stopped, closed its file
    assert not any(map(_alive, pids.values()))


def test_the_failed_node_is_named_with_the_cause_its_error_line_gives(tmp_path):
    """Observed: `run_hw.sh: the run failed: servo_bridge (pid N): exit status 1; logs in DIR`
    whatever the fault, the cause only in the node's log. The failure names the cause from the
    node's own last `NAME: error: ...` line (a composed container's names the node); a node
    that wrote none (killed) is named with its exit status alone."""
    import subprocess

    (tmp_path / "servo_bridge.log").write_text(
        "[ERROR] [1.0] [servo_bridge]: ending the run: FAULT: drive 1 FAULT\n"
        "servo_bridge: error: an older line\n"
        "servo_bridge: error: HardwareFault: FAULT: drive 1 FAULT; drives quick-stopped\n")
    (tmp_path / "control_chain.log").write_text("control_chain: error: servo_bridge: HardwareFault: FAULT: x\n")
    (tmp_path / "ik_resolver.log").write_text("[INFO] [1.0] [ik_resolver]: running\n")

    def failure(pid, reason):
        shell = (f'source {REPO_ROOT}/scripts/graph.sh; AVIC_RUN_DIR={tmp_path}; AVIC_PIDS=(11 12 13); '
                 f'AVIC_EXE=([11]=servo_bridge [12]=control_chain [13]=ik_resolver); avic_fail {pid} "{reason}" 2>/dev/null; '
                 'echo "$AVIC_FAILURE"')
        done = subprocess.run(["bash", "-c", shell], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    assert failure(11, "exit status 1") == \
        "servo_bridge (pid 11): HardwareFault: FAULT: drive 1 FAULT; drives quick-stopped (exit status 1)"
    assert failure(12, "exit status 1") == "control_chain (pid 12): servo_bridge: HardwareFault: FAULT: x (exit status 1)"
    assert failure(13, "killed by SIGKILL") == "ik_resolver (pid 13): killed by SIGKILL"


def test_the_deadline_comes_from_the_duration(ros_processes, tmp_path):
    """The run's deadline was a fixed 3600 s. It is the start-up allowance plus the duration at
    the slowest measured lockstep rate with margin; a plant past it fails the run, named."""
    import subprocess

    def deadline(*args, **env):
        return subprocess.run(["bash", "-c", f'source {REPO_ROOT}/scripts/graph.sh && avic_deadline "$@"', "-",
                               *args], capture_output=True, text=True, env={**os.environ, **env}, timeout=60)

    assert deadline("flat").stdout == f"{math.ceil(90 + 10.0 * 4 / 0.17)}\n"        # flat: 10 s
    assert deadline("flat", "1.0").stdout == f"{math.ceil(90 + 1.0 * 4 / 0.17)}\n"
    assert deadline("flat", "1.0", AVIC_STARTUP_S="0", AVIC_SLOWEST_RTF="100").stdout == "1\n"

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--duration", "1", "--out", str(out)],
                                 extra_env={"AVIC_STARTUP_S": "0", "AVIC_SLOWEST_RTF": "100"})
    assert script.wait(60) == 1, script.stderr()[-3000:]
    plant = f"plant_sim (pid {_started(script)['plant_sim']})"
    assert f"graph: {plant} failed first: still running after its deadline of 1 s" in script.stderr()


def test_a_second_shell_joins_the_graph_by_its_domain_id(ros_processes, tmp_path):
    """Sourcing graph.sh always drew a new domain, so a second shell could not join a running
    graph. A ROS_DOMAIN_ID already set is honoured (the test's, here): a second shell with it
    hears the run's /clock, and a second run_sim.sh refuses that domain while it is in use."""
    domain = ros_processes.domain_id
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--out", str(tmp_path / "run")])
    script.wait_for_output(rf"graph: ROS_DOMAIN_ID={domain} \(from the environment\)", 60.0, stream="stderr")
    script.wait_for_output(r"started plant_sim \(pid \d+\)", 60.0, stream="stderr")
    listen = ("from rosgraph_msgs.msg import Clock\nimport rclpy\nrclpy.init()\nnode = rclpy.create_node('joiner')\n"
              "got = []\nnode.create_subscription(Clock, '/clock', got.append, 10)\n"
              "while len(got) < 10:\n    rclpy.spin_once(node, timeout_sec=1.0)\nprint('heard the clock')\n")
    joiner = ros_processes.start("joiner", ["bash", "-c", f"source {REPO_ROOT}/scripts/graph.sh && "
                                            f"avic_ros_environment && exec {sys.executable} -c \"$0\"", listen])
    assert joiner.wait(60) == 0 and "heard the clock" in joiner.stdout(), joiner.stderr()[-2000:]
    second = ros_processes.start("run_sim2", ["bash", SCRIPT, "flat", "--out", str(tmp_path / "run2")])
    assert second.wait(60) == 2, second.stderr()[-2000:]
    assert f"ROS_DOMAIN_ID={domain} is in use on this host" in second.stderr()
    script.signal(signal.SIGINT)
    assert script.wait(30) == 130


def test_bootstrap_says_what_pip_is_at_while_it_installs(tmp_path):
    """Observed: a fresh clone's install printed one line, then nothing for 2-3 minutes. While pip
    runs (here a stand-in python whose pip takes 6 s), a line every 3 s says how long it has taken
    and what pip is at; the end says how long the install took."""
    import subprocess

    fake = tmp_path / "python3"
    fake.write_text("#!/bin/bash\n"
                    'if [ "$2" = venv ]; then mkdir -p "$3/bin" && cp "$0" "$3/bin/python"; exit 0; fi\n'
                    'if [ "$2" = pip ] && [[ " $* " != *" --no-deps "* ]]; then\n'
                    '  echo "Collecting numpy>=1.26 (from -r requirements.txt (line 1))"; sleep 3\n'
                    '  echo "Installing collected packages: numpy"; sleep 3\nfi\n')
    fake.chmod(0o755)
    venv = tmp_path / "venv"
    done = subprocess.run(["bash", str(REPO_ROOT / "scripts" / "bootstrap.sh")], capture_output=True, text=True,
                          env={**os.environ, "AVIC_VENV": str(venv), "PYTHON": str(fake)}, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stderr.splitlines()
    assert lines[:2] == [f"bootstrap: creating {venv}", f"bootstrap: installing dependencies into {venv} (2-3 "
                         "minutes on a fresh machine; once only)"], lines
    during = [re.fullmatch(r"bootstrap: installing, (\d+) s: (collecting numpy>=1\.26|installing the packages)", line)
              for line in lines[2:-1]]
    assert during and all(during), lines
    assert re.fullmatch(r"bootstrap: installed in \d+ s", lines[-1]), lines


def test_bootstrap_refuses_a_venv_that_runs_another_checkouts_avic(tmp_path):
    """Observed: this checkout's scripts run with AVIC_VENV at another checkout's venv reinstalled
    this tree, editable, into it (setup.py differed), and that checkout's own scripts then ran this
    tree's code. A venv whose avic comes from another tree is refused in one line, exit 2, before
    pip runs (here a stand-in python: its avic is in OTHER, and it notes any pip call)."""
    import subprocess

    other = tmp_path / "other"
    fake = tmp_path / "python3"
    fake.write_text("#!/bin/bash\n"
                    f'if [ "$1" = -P ]; then echo "{other}"; exit 0; fi\n'
                    f'echo "$*" >> "{tmp_path / "calls"}"\n')
    fake.chmod(0o755)
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").symlink_to(fake)
    done = subprocess.run(["bash", str(REPO_ROOT / "scripts" / "bootstrap.sh")], capture_output=True, text=True,
                          env={**os.environ, "AVIC_VENV": str(venv)}, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        f"bootstrap: {venv} runs avic from {other}, not from this checkout ({REPO_ROOT}): give this checkout a "
        f"venv of its own (unset AVIC_VENV for {REPO_ROOT}/.venv, or point it at another directory)"]
    assert not (tmp_path / "calls").exists()       # no pip, no kernels


def _chain_running(script, out, timeout_s=180.0) -> int:
    """control_chain's pid once its plant has released step 0 (run_sim.sh --composed)."""
    log = out / "control_chain.log"
    deadline = time.monotonic() + timeout_s
    while not (log.exists() and "graph complete; running" in log.read_text()):
        assert time.monotonic() < deadline and script.running(), script.stderr()[-3000:]
        time.sleep(0.05)
    return _started(script)["control_chain"]


def test_a_killed_composed_chain_leaves_its_recording_to_avic_recover(ros_processes, tmp_path, capsys):
    """run_sim.sh --composed, control_chain SIGKILLed mid-run (the recorder in it): the script fails
    naming it; run.mcap is not closed, holds every step from the first to where it ends, with no
    gap, and `avic recover` makes it a complete file that `avic analyze` reads as a run ended early.
    That a kill loses under 100 ms (the chunks and the queue's drain) is test_recording's
    test_a_composed_recorders_file_holds_all_but_its_last_50_ms_at_any_time."""
    from avic_ros.messages import to_ns
    from avic_sim import cli
    from avic_sim.recording.reader import is_complete, iter_messages

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--composed", "--duration", "14",
                                             "--out", str(out)])
    pid = _chain_running(script, out)
    time.sleep(2.0)
    os.kill(pid, signal.SIGKILL)   # this test's own chain
    assert script.wait(60) == 1, script.stderr()[-3000:]
    assert script.stderr().splitlines()[-1] == (f"run_sim.sh: the run failed: control_chain (pid {pid}): killed by "
                                                f"SIGKILL; logs in {out}")
    broken, fixed = out / "run.mcap", tmp_path / "fixed.mcap"
    assert not is_complete(broken)
    capsys.readouterr()
    assert cli.main(["recover", str(broken), str(fixed)]) == 0
    assert "was truncated" in capsys.readouterr().out
    stamps = [to_ns(m.message.header.stamp) for m in iter_messages(fixed, topics=["/wrench"])]
    assert len(stamps) > 10 and sorted(set(stamps)) == [k * 1_000_000 for k in range(len(set(stamps)))]
    assert cli.main(["analyze", str(fixed), "--json"]) == 3     # complete as a file, the run ended early
    said = capsys.readouterr().err
    assert "the run ended early" in said and "not closed" not in said, said


def test_a_composed_recorder_whose_file_cannot_be_opened_stops_the_chain_before_step_0(ros_processes, tmp_path):
    """run_sim.sh --composed with run.mcap taken (a directory): control_chain exits 2 on the
    recorder's `output`, one line naming it and why, before its plant published anything."""
    out = tmp_path / "run"
    (out / "run.mcap").mkdir(parents=True)
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--composed", "--duration", "1",
                                             "--out", str(out)])
    assert script.wait(120) == 1, script.stderr()[-3000:]
    line = (f"control_chain: error: recorder: invalid parameter 'output' = '{out}/run.mcap': cannot be written: "
            "Is a directory")
    log = (out / "control_chain.log").read_text()
    assert line in log.splitlines() and "graph complete" not in log, log[-2000:]
    assert script.stderr().splitlines()[-1].startswith("run_sim.sh: the run failed: control_chain (pid ")
    assert "exit status 2" in script.stderr().splitlines()[-1], script.stderr()[-2000:]
