"""End to end: scripts/run_hw.sh --emulate, the hardware graph on emulated hardware.

drive_emulator (3 drives on a python-can udp_multicast bus in the interface-local ff11:: scope,
plus an ATI Net F/T on 127.0.0.1) <-> servo_bridge (lockstep) -> ft_sensor_driver (netft) ->
impedance_controller (AVIC) -> ik_resolver -> servo_bridge, recorded by the recorder. Its
metrics, from its MCAP, are compared with the batch run of the same scenario.

What the bus adds, and so the tolerances:
- quantisation: 4096 increments per motor turn through 60:1 is 25.6 urad per joint increment,
  ~10 um at the tool, 0.1 N against the flat wall's 10 kN/m; the Net F/T counts (1e6 per N)
  add nothing visible;
- one control period more of transport: the drive latches the CSP target at the next SYNC
  (the batch plant takes the command at once), so contact starts a few steps later and the
  first transient differs by up to ~2 N;
- effort and velocity at the drive's resolution (0x606C in rpm, TPDO2 every 4 SYNCs).
Once the transient has decayed (t >= 0.6 s of the 1 s run) the two force traces agree to
0.3 N (three encoder increments), the steady state to 0.1 N; the joint paths to 2 mrad; the
manipulability mean to 0.1 %.
"""
import json
import os
import re
import time

import numpy as np
import pytest
from ros_processes import REPO_ROOT

RUN_HW = str(REPO_ROOT / "scripts" / "run_hw.sh")
EMULATED_BUS = (r"  bus              emulated CAN bus over UDP multicast group ff11:7079:7468:6f6e:6465:6d6f:6d63:6173 "
                r"port \d+ \(avic_udp, this host only\)")


def end_summary(err: str) -> list[str]:
    """The lines of run_hw.sh's summary of servo_bridge at the end of the run (from its stderr)."""
    lines = err.splitlines()
    start = lines.index("run_hw.sh: servo_bridge at the end of the run:") + 1
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("  ")), len(lines))
    return lines[start:end]


def start_lockstep_run(ros_processes, out, duration_s: float = 2.0):
    """`run_hw.sh flat --emulate --json` (lockstep) into `out`, returned once servo_bridge is
    running its cycle (its log says so), the script still alive (120 s at most)."""
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--duration", str(duration_s),
                                            "--json", "--out", str(out)])
    log = out / "servo_bridge.log"
    deadline = time.monotonic() + 120
    while not (log.exists() and "running (lockstep)" in log.read_text()):
        assert time.monotonic() < deadline and script.running(), script.stderr()[-3000:]
        time.sleep(0.1)
    return script


DURATION_S = 1.0


@pytest.mark.parametrize("profile, composed", [("epos4", False), ("myrio", False), ("epos4", True)],
                         ids=["epos4", "myrio", "epos4-composed"])
def test_emulated_hardware_graph_matches_the_simulated_run(ros_processes, tmp_path, profile, composed):
    """composed: run_hw.sh --composed, servo_bridge and the chain's three nodes in one process."""
    from avic_control.scenario import load_scenario
    from avic_sim.recording.reader import iter_messages
    from avic_sim.recording.series import run_log_from_mcap
    from avic_sim.simulator import run, run_metrics

    out = tmp_path / "run"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate",
                                            "--profile", profile, "--duration", str(DURATION_S), "--json",
                                            "--out", str(out), *(["--composed"] if composed else [])])
    assert script.wait(180) == 0, script.stderr()[-3000:]
    hw_metrics = json.loads(script.stdout())
    bridge_log = (out / ("control_chain.log" if composed else "servo_bridge.log")).read_text()
    assert "drives enabled" in bridge_log and "'state': 'RUNNING'" in bridge_log, bridge_log[-2000:]
    # lockstep: one plant period per SYNC, never one held for a late SYNC, none counted late (free-run only)
    assert re.search(r"^STOPPING after \d+ plant steps \(0 held for late SYNCs, 0 SYNCs early, 0 SYNCs taken a "
                     r"period or more late\); work per SYNC p50 \d+ us, p99 \d+ us",
                     (out / "drive_emulator.log").read_text(), re.M)

    # servo_bridge's summary for people, in words (it printed a raw dict, the bus as avic_udp:ff11:...)
    summary = end_summary(script.stderr())
    assert re.fullmatch(EMULATED_BUS, summary[0]), summary
    assert summary[1] == "  state            RUNNING: the drives followed the commands to the end", summary
    assert int(re.fullmatch(r"  cycles           (\d+) at 1000 Hz \(one SYNC each, the start-up and the end "
                            r"included\)", summary[2]).group(1)) > 1000, summary
    assert summary[3] == "  skipped cycles   none: lockstep, each cycle waits for the chain's answer (no deadline)"
    assert re.fullmatch(r"  missed feedback  \d+ \(drive answers to a SYNC not in within its cycle, .*\)", summary[4])
    assert summary[6:] == ["  watchdog trips   0 (quick stops: no command for command_timeout_s 0.05 s)",
                           "  faults           0 latched (the watchdog's included), 0 reset"], summary
    assert "run_hw.sh: warning: " not in script.stderr()

    hw = run_log_from_mcap(out / "run.mcap")
    batch = run(load_scenario("flat"), "avic", "dls", duration=DURATION_S, progress=False)
    assert hw_metrics.pop("recording")["complete"]  # avic analyze: every step of the run is in the file
    assert hw_metrics == json.loads(json.dumps(run_metrics(hw)))  # run_hw.sh prints avic analyze's metrics
    # the same steps, every step present
    assert np.array_equal(hw.t, batch.t)
    assert not np.isnan(hw.q).any() and not np.isnan(hw.q_cmd).any()

    # /joint_states as plant_sim publishes them
    js = [m for m in iter_messages(out / "run.mcap", topics=["/joint_states"])]
    msg = js[-1].message
    assert list(msg.name) == ["joint1", "joint2", "joint3"] and msg.header.frame_id == "base_link"
    assert len(msg.position) == len(msg.velocity) == len(msg.effort) == 3

    f_hw = np.linalg.norm(hw.wrench[:, :2], axis=1)
    f_b = np.linalg.norm(batch.wrench[:, :2], axis=1)
    late = hw.t >= 0.6
    assert np.max(np.abs(f_hw - f_b)[late]) < 0.3
    assert abs(np.mean(f_hw[hw.t >= 0.9]) - np.mean(f_b[batch.t >= 0.9])) < 0.1
    assert np.max(np.abs(hw.q - batch.q)) < 2e-3
    m_hw, m_b = run_metrics(hw), run_metrics(batch)
    assert m_hw["manipulability"]["mean"] == pytest.approx(m_b["manipulability"]["mean"], rel=1e-3)
    assert abs(m_hw["force"]["max_N"] - m_b["force"]["max_N"]) < 2.0
    assert m_hw["contact_lost_fraction"] == 0.0


def test_run_hw_help_names_every_option_its_defaults_and_exit_codes():
    """Its help lacked --json, --out's default, the exit codes and how to turn SCHED_FIFO and the
    memory lock off."""
    import subprocess

    script = open(RUN_HW).read()
    parsed = set(re.findall(r"^    (--[a-z-]+)\)", script, re.M)) | {"--composed", "--live", "--json", "--emulate"}
    done = subprocess.run(["bash", RUN_HW, "--help"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert [o for o in sorted(parsed) if o not in done.stdout] == []
    for said in ("default runs/hw-SCENARIO-CONTROLLER-IK-TIME", "--json: as JSON on stdout",
                 "fifo_priority: 0, lock_memory: false", "AVIC_EMULATOR_FIFO", "a real-time\nfactor only in lockstep",
                 "Exit codes: 0 a complete run with the drives RUNNING at its end; 1 a failed run or drives not\n"
                 "RUNNING at the end; 2 bad input (nothing started); 3 the recording does not hold the whole run"):
        assert said in done.stdout, said


def _log_time(log: str, pattern: str) -> float:
    """The wall time (s) of the first ROS log line matching pattern."""
    return float(re.search(r"^\[\w+\] \[(\d+\.\d+)\] " + pattern, log, re.M).group(1))


@pytest.mark.parametrize("inject, message", [
    ("emcy@nan", "SECONDS must be a finite number >= 0 before the end of the run at 5 s, got 'nan'"),
    ("heartbeat_loss@6", "SECONDS must be a finite number >= 0 before the end of the run at 5 s, got '6'"),
    ("emcy@1:joint=0", "joint must be 1..3, one of the 3 drives, got 0"),
    ("emcy@1:joint=9", "joint must be 1..3, one of the 3 drives, got 9"),
    ("following_error@1:offset=0.5", "following_error (epos4) takes joint, offset_rad, not offset"),
], ids=["nan", "after-the-run", "joint-0", "joint-9", "unknown-key"])
def test_run_hw_refuses_a_bad_inject_before_it_starts_anything(tmp_path, inject, message):
    """run_hw.sh started drive_emulator first, which took `@nan` (never injected, exit 0), joint=0
    (drive 3 faulted), joint=9 (raised mid-run) and unknown keys. Now drive_emulator --check-inject
    refuses each, with the run's duration, before the run directory, the ROS environment or any process."""
    import subprocess

    out = tmp_path / "run"
    done = subprocess.run(["bash", RUN_HW, "flat", "--emulate", "--duration", "5", "--inject", "heartbeat_loss@1",
                           "--inject", inject, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stderr) == (2, f"drive_emulator: error: --inject {inject!r}: {message}\n")
    assert not out.exists()


@pytest.mark.parametrize("joint", [1, 2])
def test_a_latched_drive_fault_ends_the_run_within_a_second(ros_processes, tmp_path, joint):
    """Observed: `drive_emulator --inject heartbeat_loss@3:joint=1` (or joint=2) under `run_hw.sh
    --emulate flat --duration 5`: `drive 1 silent (heartbeat lost)` reached /diagnostics, then
    nothing more happened and the script never exited. Now servo_bridge quick-stops the drives
    and exits 1, the script stops the other nodes and the recorder closes its file, within 1 s."""
    from avic_sim.recording.reader import is_complete, iter_messages, read_metadata

    out = tmp_path / "run"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--duration", "5", "--inject",
                                            f"heartbeat_loss@3:joint={joint}", "--out", str(out)])
    assert script.wait(120) == 1, script.stderr()[-3000:]
    err = script.stderr()
    pids = dict(re.findall(r"started (\w+) \(pid (\d+)\)", err))
    # lockstep: the step the silent drive did not answer latches at once (BridgeLoop), before the
    # heartbeat consumer's time-out (1 s in emulation) says it too
    silent = rf"drive {joint} silent \(nothing from node {joint} for 0\.\d\d s\)"
    cause = re.search(rf"FAULT: {silent}: no feedback of step \d+ \(\d+\.\d{{6}} s\)", err).group(0)
    assert err.splitlines()[-1] == f"run_hw.sh: the run failed: servo_bridge (pid {pids['servo_bridge']}): " \
                                   f"HardwareFault: {cause}; drives quick-stopped (exit status 1); logs in {out}", \
        err[-3000:]
    assert f"servo_bridge: error: HardwareFault: {cause}; drives quick-stopped" in err
    # the end of its log that graph.sh shows: the lines before the summary, not the summary's
    tail = [line for line in err.splitlines() if line.startswith("graph:   | ")]
    assert len(tail) == 5 and not any("]: end: " in line for line in tail), tail
    assert tail[-1] == f"graph:   | servo_bridge: error: HardwareFault: {cause}; drives quick-stopped", tail
    # a failed run's summary too, just before that last line: the fault and what to check
    summary = end_summary(err)
    assert err.splitlines()[-len(summary) - 2] == "run_hw.sh: servo_bridge at the end of the run:"
    assert summary[1] == "  state            FAULT: a fault latched, the drives were stopped (the causes below)"
    first = summary.index(f"  fault            {cause.removeprefix('FAULT: ')}")   # then the causes latched since
    assert summary[first + 1] == "    check          the emulated drives' log (drive_emulator.log) and the machine's load"
    assert re.fullmatch(r"  faults           1 latched \(the watchdog's included\), 0 reset; \d cause\(s\) below",
                        summary[first - 1]), summary
    # /run_end ends the other nodes on their own (exit 0); the script stops the emulator and any
    # node still up: none is reported as failed
    stopped = re.search(r"^graph: stopped (.*)$", err, re.M).group(1).split(", ")
    peers = ("drive_emulator", "recorder", "ft_sensor_driver", "impedance_controller", "ik_resolver")
    assert stopped[0] == f"drive_emulator (pid {pids['drive_emulator']})"
    assert set(stopped) <= {f"{name} (pid {pids[name]})" for name in peers}, stopped
    assert "failed first: exit status 1" in err and err.count("failed first") == 1, err[-3000:]
    assert f"[recorder]: the run failed (servo_bridge: {cause}; drives quick-stopped): stopping" in \
        (out / "recorder.log").read_text()
    latched = _log_time((out / "servo_bridge.log").read_text(), rf"\[servo_bridge\]: {silent}")
    closed = _log_time((out / "recorder.log").read_text(), r"\[recorder\]: wrote ")
    assert 0 < closed - latched < 1.0, closed - latched
    end = read_metadata(out / "run.mcap")["avic_run_end"]
    assert is_complete(out / "run.mcap") and "steps_missing" in end
    assert end["run_failed"] == f"servo_bridge: {cause}; drives quick-stopped"
    from avic_sim.recording.series import run_log_from_mcap

    status = run_log_from_mcap(out / "run.mcap").extra["recording"]       # what `avic analyze` says
    assert not status["complete"] and status["notes"][0] == f"the run failed: {end['run_failed']}", status
    recorded = [s.message for m in iter_messages(out / "run.mcap", topics=["/diagnostics"]) for s in m.message.status]
    assert cause.removeprefix("FAULT: ") in recorded, recorded[-10:]


LATCHED = [("ft_status", r"ft_sensor_driver: F/T fault latched: sensor status 0x80000000"),
           ("ft_dropout", r"ft_sensor_driver: F/T fault latched: no RDT record for 0\.\d{3} s \(fault_after_s 0\.5\)"),
           ("truncated", r"drive 1 TPDO1 0x181 of 3 bytes rejected \(6 expected\): no feedback of step \d+ "
                         r"\(\d+\.\d{6} s\)")]


@pytest.mark.parametrize("kind, cause", LATCHED, ids=[kind for kind, _ in LATCHED])
def test_a_latched_f_t_or_bus_fault_ends_the_run_at_once_with_its_own_cause(ros_processes, tmp_path, capnotes, kind,
                                                                            cause):
    """Observed: `run_hw.sh flat --emulate --inject ft_status@1` (or ft_dropout): ft_sensor_driver
    latched `sensor status 0x80000000`, then the run ended 5 s later with `no /wrench ...:
    ft_sensor_driver went silent`; `--inject truncated@1` ran to the end with one step missing on
    every topic and `avic analyze` blamed the recorder. Now each ends within a fraction of the
    5 s of resends, as a drive fault does: the drives quick-stopped (servo_bridge says so once
    they reported it), its own cause on the script's failure line, in /run_end and the file's
    avic_run_end, and first in `avic analyze`, which then ends the run at its /run_end's step:
    the quick stop's /joint_states are not stray, and no step after the end counts as missed."""
    from avic_sim import cli
    from avic_sim.recording.reader import iter_messages, read_metadata

    out = tmp_path / "run"
    mcap = out / "run.mcap"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--duration", "5", "--inject",
                                            f"{kind}@3", "--out", str(out)])
    assert script.wait(150) == 1, script.stderr()[-3000:]
    err = script.stderr()
    pids = dict(re.findall(r"started (\w+) \(pid (\d+)\)", err))
    fault = rf"FAULT: {cause}; drives quick-stopped"
    assert re.fullmatch(rf"run_hw\.sh: the run failed: servo_bridge \(pid {pids['servo_bridge']}\): HardwareFault: "
                        rf"{fault} \(exit status 1\); logs in {re.escape(str(out))}", err.splitlines()[-1]), err[-3000:]
    assert "failed first: exit status 1" in err and err.count("failed first") == 1, err[-3000:]
    end = read_metadata(mcap)["avic_run_end"]
    assert re.fullmatch(f"servo_bridge: {fault}", end["run_failed"]), end["run_failed"]
    [run_end] = [m for m in iter_messages(mcap, topics=["/run_end"])]
    assert run_end.message.status[0].message == end["run_failed"].removeprefix("servo_bridge: ")
    # at once: from the fault's injection to the recorder's receipt of /run_end, far below the
    # 5 s of resends that ended it before (the F/T dropout itself takes fault_after_s, 0.5 s)
    injected = float(re.search(r"^INJECTED .*, wall clock (\d+\.\d+) s$",
                               (out / "drive_emulator.log").read_text(), re.M).group(1))
    assert 0 < run_end.publish_time_ns / 1e9 - injected < 3.0, run_end.publish_time_ns / 1e9 - injected   # run_clock
    # the bridge latched the cause itself (its FAULT event), then ended: the drives quick-stopped
    bridge = [s for m in iter_messages(mcap, topics=["/diagnostics"]) for s in m.message.status
              if s.hardware_id == "servo_bridge" and re.fullmatch(cause, s.message)]
    assert bridge, [s.message for m in iter_messages(mcap, topics=["/diagnostics"]) for s in m.message.status][-10:]
    capnotes.readouterr()
    assert cli.main(["analyze", str(mcap)]) == 3
    said = capnotes.readouterr().err.splitlines()
    assert said[0] == f"avic analyze: {mcap}: the run failed: {end['run_failed']}"
    # judged by the owner's steps up to its /run_end (sim time: its step): the quick stop's
    # cycles, answered or not, are no stray, and no step after the end is missing
    stamp = run_end.message.header.stamp
    last_ms = (stamp.sec * 10**9 + stamp.nanosec) // 10**6
    assert said[1] == (f"avic analyze: {mcap}: the run ended early: its last step is at {last_ms / 1000:.3f} s of "
                       f"5.000 s ({last_ms + 1} of 5001 steps)"), said
    assert not any("stray" in line and "/joint_states" in line for line in said), said
    missing = json.loads(end["steps_missing"])
    assert end["run_end_ns"] == str(stamp.sec * 10**9 + stamp.nanosec), end
    assert all(0 <= n <= last_ms + 1 for n in missing.values()), (missing, last_ms)


def test_free_run_composed_hardware_graph_runs_on_the_wall_clock(ros_processes, tmp_path):
    """run_hw.sh --emulate --composed --timing free-run: the drives stay RUNNING; /joint_states is
    stamped with the wall clock and every node counts from the first step; the cycle runs on the
    executor's thread, prepared for real time (SCHED_FIFO 50 from config/servo_bridge.yaml as
    root); the emulated plant follows the wall clock; `avic analyze` reads the recording as a
    complete free-run run. Function only: how many cycles this machine skips is bench_rates'.
    The watchdog gets 0.5 s (a loaded CI machine stalls a process for tens of ms)."""
    from avic_ros.messages import to_ns
    from avic_sim.recording.reader import iter_messages
    from avic_sim.recording.series import run_log_from_mcap

    extra = tmp_path / "extra.yaml"
    extra.write_text("servo_bridge:\n  ros__parameters:\n    command_timeout_s: 0.5\n")
    out = tmp_path / "run"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--composed", "--timing", "free-run",
                                            "--rate", "250", "--set", "sensor.cutoff_hz=100.0", "--duration", "1.0",
                                            "--params-file", str(extra), "--json", "--out", str(out)])
    assert script.wait(180) == 0, script.stderr()[-3000:]
    metrics = json.loads(script.stdout())
    status = metrics["recording"]
    assert status["complete"] and status["stamps"] == "wall clock", status
    assert metrics["real_time_factor"] is None   # the run went at the wall clock's pace: it has none
    # the period grid covers the wall-clock second; how much of it ran is the machine's (100 of
    # 252 steps on a loaded one)
    assert status["steps"] + status["cycles_skipped"] >= 250 and status["steps"] >= 25, status
    chain_log = (out / "control_chain.log").read_text()
    assert "'state': 'RUNNING'" in chain_log and "'watchdog': 0" in chain_log, chain_log[-2000:]
    assert "[recorder]: wrote " in chain_log and not (out / "recorder.log").exists()   # the chain recorded itself
    recording = "SCHED_FIFO 39" if os.geteuid() == 0 else "SCHED_OTHER (SCHED_FIFO refused"
    assert f"[recorder]: recording thread: {recording}" in chain_log, chain_log[-2000:]   # below the cycle's 50
    scheduler = "SCHED_FIFO 50" if os.geteuid() == 0 else "SCHED_OTHER (SCHED_FIFO refused"
    assert f"[servo_bridge]: real time: scheduler {scheduler}" in chain_log, chain_log[-2000:]
    # said before it is taken, with how to run without
    intent = ("[servo_bridge]: real time: taking SCHED_FIFO 50 (the OS permitting) for the cycle's thread, a "
              "memory lock (mlockall) for the whole process and a CPU latency request of 0 us for every CPU (idle "
              "CPUs poll); to run without: fifo_priority:=0, lock_memory:=false, cpu_latency_us:=-1 "
              "(servo_bridge parameters; run_hw.sh: --params-file)")
    assert chain_log.index(intent) < chain_log.index("[servo_bridge]: real time: scheduler"), chain_log[-2000:]
    # the summary: the cycles its loop skipped, and a warning exactly when they are more than 1 %
    err = script.stderr()
    summary = end_summary(err)
    assert re.fullmatch(EMULATED_BUS, summary[0]), summary
    assert summary[1].startswith(f"  real time        scheduler {scheduler}"), summary
    held = "at most 0 us to leave (latency request held, idle CPUs poll)" if os.geteuid() == 0 else "any idle state"
    assert summary[1].endswith(f"; CPU idle {held}") or os.geteuid() != 0, summary
    assert summary[2] == "  state            RUNNING: the drives followed the commands to the end", summary
    cycles = int(re.fullmatch(r"  cycles           (\d+) at 250 Hz .*", summary[3]).group(1))
    skipped, total, share = re.fullmatch(r"  skipped cycles   (\d+) of (\d+) \((\d+\.\d\d) %\): periods in which the "
                                         r"loop was late and sent no SYNC, deadlines missed .*", summary[4]).groups()
    assert int(total) == cycles + int(skipped) and float(share) == round(100 * int(skipped) / int(total), 2)
    warned = [line for line in err.splitlines() if line.startswith("run_hw.sh: warning: ")]
    assert len(warned) == (int(skipped) > 0.01 * int(total)), (summary, warned)
    assert "real-time factor" not in err + script.stdout()
    if os.geteuid() == 0:   # the events executor's timer thread at the cycle's priority too (realtime.register_wakers)
        assert re.search(r"real time: scheduler SCHED_FIFO 50 \(and the [1-9]\d* thread\(s\) waking it\);", chain_log)
    emulator = (out / "drive_emulator.log").read_text()
    # the emulated drives at SCHED_FIFO 40 in free-run (run_hw.sh), below the cycle's 50
    emulated = "SCHED_FIFO 40" if os.geteuid() == 0 else "SCHED_OTHER (SCHED_FIFO refused"
    assert re.search(rf"^READY drive_emulator .*; scheduler {re.escape(emulated)}", emulator, re.M), emulator
    said = ("drive_emulator: real time: taking SCHED_FIFO 40 (the OS permitting) for every thread of the emulator; "
            "to run without: --fifo-priority 0 (run_hw.sh: AVIC_EMULATOR_FIFO=0)\n")
    assert -1 < emulator.find(said) < emulator.index("READY drive_emulator"), emulator   # said before it is taken
    assert re.search(r"^STOPPING after \d+ plant steps \(\d+ held for late SYNCs, \d+ SYNCs early, \d+ SYNCs taken a "
                     r"period or more late\)", emulator, re.M), emulator
    def stamps(topic):
        return sorted(to_ns(m.message.header.stamp) for m in iter_messages(out / "run.mcap", topics=[topic]))

    origin, first_wrench = stamps("/joint_states")[0], stamps("/wrench")[0]
    assert abs(origin * 1e-9 - time.time()) < 300     # the wall clock, not sim time
    hw = run_log_from_mcap(out / "run.mcap")
    # times from the run's first step; the rows are /wrench's, whose first step may come a few
    # cycles later (the F/T stream's first fresh sample: an unanswered step before it)
    assert hw.t[0] == (first_wrench - origin) / 1e9 and 0.99 < hw.t[-1] <= 1.01 and np.all(np.diff(hw.t) > 0)
    assert metrics["contact_lost_fraction"] == 0.0 and np.isfinite(metrics["force"]["rms_error_N"])


def test_a_running_hardware_graph_is_deactivated_and_reactivated_through_the_lifecycle_services(
        ros_processes, tmp_path):
    """run_hw.sh --emulate (lockstep): `avic_lifecycle set servo_bridge deactivate`, then activate,
    in the middle of the run, nothing restarted: the drives quick-stopped and disabled, enabled
    again, and the run ends complete in RUNNING."""
    out = tmp_path / "run"
    script = start_lockstep_run(ros_processes, out)
    log = out / "servo_bridge.log"
    time.sleep(1.0)
    for transition, state in (("deactivate", "inactive"), ("activate", "active")):
        step = ros_processes.start_module(f"lifecycle_{transition}", "avic_ros.lifecycle",
                                          "set", "servo_bridge", transition)
        assert step.wait(60) == 0, step.stderr()
        assert step.stdout().strip() == f"servo_bridge: {transition}: now {state}"
        time.sleep(1.0)
    assert script.wait(180) == 0, script.stderr()[-3000:]
    metrics = json.loads(script.stdout())
    assert metrics["recording"]["complete"]
    text = log.read_text()
    assert text.count("drives enabled") == 2, text[-3000:]
    assert "deactivated: drives quick-stopped and disabled" in text
    assert "'state': 'RUNNING'" in text.split("done: ")[-1]


def test_a_composed_recording_that_cannot_grow_stops_the_drives_and_stays_recoverable(ros_processes, tmp_path,
                                                                                      capsys):
    """run_hw.sh --emulate --composed, and mid-run control_chain's file cannot grow any more (the
    RLIMIT_FSIZE of its writing process set just above run.mcap's size: writes fail with EFBIG, as
    on a full disk with ENOSPC): the recorder says so on /run_fault, servo_bridge quick-stops the drives and ends the
    run; the script exits 1 with one line naming the cause; `avic recover` completes what the
    file holds, every step from the first without a gap."""
    import resource

    from avic_ros.messages import to_ns
    from avic_sim import cli
    from avic_sim.recording.reader import iter_messages

    out = tmp_path / "run"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--composed", "--duration", "14",
                                            "--out", str(out)])
    log, mcap = out / "control_chain.log", out / "run.mcap"
    deadline = time.monotonic() + 180
    while not (log.exists() and "drives enabled" in log.read_text() and mcap.stat().st_size > 20_000):
        assert time.monotonic() < deadline and script.running(), script.stderr()[-3000:]
        time.sleep(0.05)
    pid = int(re.search(r"started control_chain \(pid (\d+)\)", script.stderr()).group(1))
    writing = int(re.search(r"\[recorder\]: recording .* by process (\d+)", log.read_text()).group(1))
    resource.prlimit(writing, resource.RLIMIT_FSIZE, (mcap.stat().st_size + 20_000, resource.RLIM_INFINITY))
    assert script.wait(120) == 1, script.stderr()[-3000:]
    cause = f"recorder: cannot write {mcap}: File too large (EFBIG)"
    assert script.stderr().splitlines()[-1] == (f"run_hw.sh: the run failed: control_chain (pid {pid}): servo_bridge: "
                                                f"HardwareFault: FAULT: {cause}; drives quick-stopped (exit status 1); "
                                                f"logs in {out}"), script.stderr()[-2000:]
    chain = log.read_text()
    assert f"[servo_bridge]: ending the run: FAULT: {cause}: quick-stopping the drives" in chain, chain[-3000:]
    capsys.readouterr()
    assert cli.main(["recover", str(mcap), str(tmp_path / "fixed.mcap")]) == 0
    stamps = sorted({to_ns(m.message.header.stamp) for m in iter_messages(tmp_path / "fixed.mcap",
                                                                           topics=["/joint_states"])})
    assert len(stamps) > 10 and stamps == [k * 1_000_000 for k in range(len(stamps))]
