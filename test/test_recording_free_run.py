"""Free-run hardware recordings (servo_bridge timing free-run): every step stamped with the wall
clock, a loop that skips the cycles it cannot hold. Their analysis (avic_sim/recording/series.py)
and the steps of such a run (avic_sim/recording/steps.py, also the recorder's steps_missing).

The recording is synthetic, no ROS process: a batch run's steps on the 1 ms grid, re-stamped
EPOCH + k ms + a deterministic jitter of up to +-0.2 ms, without the cycles k % 3 == 1 and
without a 40 ms stall (k = 300..339), written by McapRunWriter as the recorder writes a
hardware run (no /clock, no /ft_sensor/raw; avic_run, then avic_run_end with the nodes'
parameters). The run is 1 s (its scenario's duration, k_e switches at 0.4 and 0.65 s); the
batch ran 1.2 s, so 0.2 s of steps follow the run's end, as the nodes' linger records them.
By hand: the run's last step is k = 1001 (k = 1000 is skipped, 999 is 0.9994 s at most from
the first), stamped 1.001352 s after the first; steps 0..1001 less 334 with k % 3 == 1, less
the stall's 27 others: 641 steps; 1002 - 641 = 361 cycles skipped; after the end, 199 cycles
of which 133 have a step.
"""
import json

import numpy as np
import pytest
from mcap_damage import with_strays

from avic_control.scenario import load_scenario
from avic_ros.topics import CDR_STAMP, TOPICS
from avic_sim import cli
from avic_sim.metrics import compute_metrics
from avic_sim.recording.batch import write_run_mcap
from avic_sim.recording.metadata import run_metadata
from avic_sim.recording.reader import iter_raw_messages
from avic_sim.recording.series import recording_status, run_log_from_mcap, series_from_mcap
from avic_sim.recording.steps import (PUBLISHED, RECORDED_STRAY, cycles_skipped, free_running, recorded_steps_missing,
                                      recorded_stray, run_steps, sim_time_steps, steps_missing, stray_note, unreceived,
                                      wall_clock_stamps)
from avic_sim.recording.writer import McapRunWriter
from avic_sim.simulator import metrics_context, run, run_metrics

PERIOD = 1_000_000
EPOCH = 1_797_470_209_706_773_024   # a servo_bridge stamp: ns since the epoch (2026-12-17)
OVERRIDES = {"duration_s": 1.0, "stiffness.times_s": [0.0, 0.4, 0.65]}
BATCH_S = 1.2
HW_TOPICS = [t for t in TOPICS if t not in ("/clock", "/ft_sensor/raw")]   # what run_hw.sh records
UNSTAMPED = ("/impedance_controller/mode", "/ik_resolver/manipulability")
NODES = {"servo_bridge": {"timing": "free-run", "stop_after_s": 0.0, "scenario": "flat", "use_sim_time": False},
         "impedance_controller": {"controller": "avic", "stop_after_s": 0.0, "use_sim_time": False}}
STEPS, SKIPPED, AFTER, LAST_K, END_S = 641, 361, 133, 1001, 1.001352   # the docstring's numbers


def jitter(k):
    return ((np.asarray(k) * 7919) % 401 - 200) * 1_000


def kept(k):
    k = np.asarray(k)
    return (k % 3 != 1) & ~((k >= 300) & (k < 340))


KS = np.flatnonzero(kept(np.arange(round(BATCH_S * 1000) + 1)))   # the grid steps the loop made
STAMPS = EPOCH + KS * PERIOD + jitter(KS)
IN_RUN = KS <= LAST_K


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    sc = load_scenario("flat", OVERRIDES)
    log = run(sc, duration=BATCH_S, progress=False)
    path = tmp_path_factory.mktemp("grid") / "grid.mcap"
    write_run_mcap(log, path)
    return sc, log, path


def end_metadata(**extra) -> dict:
    return {"nodes": json.dumps(NODES), "message_counts": "{}", "wall_time_s": "1.5", "run_failed": "",
            **{k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()}}


def write_free_run(batch, out, drop=(), end: dict | None = None):
    """The batch recording's steps KS, re-stamped STAMPS, as the recorder writes a free-run
    hardware run (log time: the stamp + 0.3 ms). drop: (topic, k) messages not written."""
    sc, _, grid = batch
    stamp_of = dict(zip(KS.tolist(), STAMPS.tolist()))
    writer = McapRunWriter(out, flush_wall_s=None, metadata=run_metadata(sc, "avic", "dls", source="ros",
                                                                          stop_after_s=0.0))
    for topic in HW_TOPICS:
        writer.add_channel(topic, TOPICS[topic])
    for _, channel, msg in iter_raw_messages(grid, topics=HW_TOPICS):
        k = msg.log_time // PERIOD
        if k not in stamp_of or (channel.topic, k) in drop:
            continue
        ns = stamp_of[k]
        data = bytearray(msg.data)
        if channel.topic not in UNSTAMPED:
            CDR_STAMP.pack_into(data, 4, ns // 10**9, ns % 10**9)
        writer.write_serialized(channel.topic, bytes(data), ns + 300_000)
    writer.close(end_metadata() if end is None else end)
    return out


@pytest.fixture(scope="module")
def free_run(batch, tmp_path_factory):
    """A clean free-run recording; its recorder is one from before steps_of_run, which counted
    duration / period - stamps received (here 1001 - 641 on every topic)."""
    out = tmp_path_factory.mktemp("free") / "run.mcap"
    return write_free_run(batch, out, end=end_metadata(steps_missing={t: 360 for t in HW_TOPICS
                                                                      if t not in UNSTAMPED}))


# --- the analysis ------------------------------------------------------------------------------

def test_times_count_from_the_first_step(free_run):
    s = series_from_mcap(free_run)
    assert s["origin_ns"] == EPOCH - 200_000 == STAMPS[0]
    assert s["stamp_ns"].tolist() == STAMPS.tolist()   # the recorded stamps, as they are
    assert s["t"][0] == 0.0 and np.array_equal(s["t"], (STAMPS - STAMPS[0]) / 1e9)
    assert s["t"][IN_RUN][-1] == END_S and s["t"][-1] == (1200 * PERIOD + jitter(1200) + 200_000) / 1e9
    assert sorted(s["stamps"]) == ["/commanded_pose", "/impedance_controller/desired_wrench",
                                   "/impedance_controller/psi", "/joint_command", "/joint_states", "/wrench"]
    assert not np.isnan(s["q"]).any() and not np.isnan(s["q_cmd"]).any()


def test_metrics_use_the_runs_time_windows(batch, free_run):
    """The metrics of the steps up to the run's end, on their times from the first step:
    exactly compute_metrics of the batch's rows at those times; and close to the batch's own."""
    sc, log, _ = batch
    hw = run_log_from_mcap(free_run)
    rows = KS[IN_RUN]
    t = (STAMPS[IN_RUN] - STAMPS[0]) / 1e9
    assert len(hw.t) == STEPS and np.array_equal(hw.t, t) and np.array_equal(hw.q, log.q[rows])
    m = run_metrics(hw)
    direct = compute_metrics(t, log.wrench[rows], log.f_d[rows], log.x[rows], log.manipulability[rows],
                             metrics_context(sc))
    assert json.dumps({k: m[k] for k in direct}, sort_keys=True) == json.dumps(direct, sort_keys=True)
    assert m["duration_s"] == END_S and m["real_time_factor"] is None   # it went at the wall clock's pace

    grid = log.t <= 1.001   # the batch's steps over the same second
    ref = compute_metrics(log.t[grid], log.wrench[grid], log.f_d[grid], log.x[grid], log.manipulability[grid],
                          metrics_context(sc))
    f, f_ref = m["force"], ref["force"]
    # each switch's peak is a step the loop made, inside its window: the batch's, to the bit
    assert f["overshoot_N"] == f_ref["overshoot_N"] and np.allclose(f["overshoot_N"], [4.2392, 4.9188], atol=1e-4)
    ss, ss_ref = f["steady_state_error_N"], f_ref["steady_state_error_N"]
    assert len(ss) == 3 and abs(ss[0] - ss_ref[0]) < 0.06   # the stall (0.30-0.34 s) is in 0.2-0.4 s
    assert np.allclose(ss[1:], ss_ref[1:], atol=0.002) and np.allclose(ss, [0.156, 0.248, -0.178], atol=1e-3)
    assert f["rms_error_N"] == pytest.approx(f_ref["rms_error_N"], abs=0.01)
    # the batch's x at t_k compared with the path at t_k + jitter: at most 0.2 ms x 0.05 m/s = 10 um more
    assert abs(m["position"]["rms_error_m"] - ref["position"]["rms_error_m"]) < 1e-5
    assert m["contact_lost_fraction"] == ref["contact_lost_fraction"] == 0.0


def test_skipped_cycles_are_deadline_misses_not_an_incomplete_recording(free_run, tmp_path, capnotes):
    status = run_log_from_mcap(free_run).extra["recording"]
    assert status["complete"] and status["notes"] == [], status["notes"]
    assert (status["steps"], status["cycles_skipped"], status["steps_after_end"]) == (STEPS, SKIPPED, AFTER)
    assert status["end_s"] == END_S and status["expected_end_s"] == 1.0 and status["expected_steps"] == 1001
    assert status["stamps"] == "wall clock" and status["origin_ns"] == STAMPS[0]
    assert status["steps_missing"] == 0 and set(status["steps_missing_by_topic"].values()) == {0}
    assert status["recorder_steps_missing"] == {}   # counted on duration / period: not this run's steps

    assert cli.main(["analyze", str(free_run)]) == 0
    out, err = capnotes.readouterr()
    assert err == "" and "| 1.001 s at 1 ms" in out
    assert "real-time factor" not in out   # run_hw.sh printed "real-time factor 0.7x" for such a run
    line = f"{STEPS} on the wall clock, {SKIPPED} cycles of the period skipped, 0 steps unanswered (deadline misses)"
    assert out.splitlines()[-1] == f"  steps                {line}"
    assert cli.main(["analyze", str(free_run), "--plot", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    assert f"| steps | {line} |" in report and "(complete, " in report


def test_steps_missing_count_per_topic_against_the_published_steps(batch, tmp_path, capnotes):
    """/joint_states 702 lost (its answers are there: still a step of the run), /wrench 501 and
    503, /joint_command 600, 602, 603; /wrench 1100 after the run's end does not count."""
    drop = {("/joint_states", 702), ("/wrench", 501), ("/wrench", 503), ("/joint_command", 600),
            ("/joint_command", 602), ("/joint_command", 603), ("/wrench", 1100)}
    path = write_free_run(batch, tmp_path / "lost.mcap", drop,
                          end_metadata(steps_missing={"/wrench": 2, "/joint_states": 0}, steps_of_run=PUBLISHED))
    status = run_log_from_mcap(path).extra["recording"]
    assert status["steps"] == STEPS and status["steps_missing"] == 2 and status["cycles_skipped"] == SKIPPED
    assert status["steps_missing_by_topic"] == {"/joint_states": 1, "/wrench": 2, "/joint_command": 3,
                                                "/impedance_controller/desired_wrench": 0,
                                                "/impedance_controller/psi": 0, "/commanded_pose": 0}
    assert status["recorder_steps_missing"] == {"/wrench": 2}
    notes = [f"steps of the run are missing (of its {STEPS} steps, the stamps the owner published, up to "
             f"{END_S:.3f} s): /joint_command 3, /joint_states 1, /wrench 2", "the recorder missed steps: /wrench 2"]
    assert not status["complete"] and status["notes"] == notes

    assert cli.main(["analyze", str(path), "--json"]) == 3
    out, err = capnotes.readouterr()
    assert json.loads(out)["recording"]["notes"] == notes
    assert err == "".join(f"avic analyze: {path}: {note}\n" for note in notes)


def test_a_step_the_chain_answered_on_no_topic_is_its_miss_not_a_loss(batch, tmp_path, capnotes):
    """Steps 800 and 801 have their /joint_states and nothing else (ft_sensor_driver had no fresh
    F/T sample: no /wrench, so no answer downstream): 2 steps unanswered, the recording complete;
    the recorder counts them the same way."""
    from avic_sim.recording.series import STEP_TOPICS

    drop = {(t, k) for t in STEP_TOPICS if t != "/joint_states" for k in (800, 801)}
    path = write_free_run(batch, tmp_path / "dropout.mcap", drop)
    status = run_log_from_mcap(path).extra["recording"]
    assert status["complete"] and status["notes"] == [], status["notes"]
    assert (status["steps"], status["steps_unanswered"], status["cycles_skipped"]) == (STEPS, 2, SKIPPED)
    assert set(status["steps_missing_by_topic"].values()) == {0}
    stamps = {t: STAMPS[IN_RUN & ~np.isin(KS, [800, 801]) if t != "/joint_states" else IN_RUN]
              for t in ("/joint_states", "/wrench", "/joint_command")}
    missing, of_run = recorded_steps_missing(stamps, NODES, PERIOD, None, None)
    assert missing == {"/joint_states": 0, "/wrench": 0, "/joint_command": 0} and of_run == PUBLISHED
    stamps["/joint_command"] = stamps["/joint_command"][1:]       # a lost message: lacks on one topic
    assert recorded_steps_missing(stamps, NODES, PERIOD, None, None)[0]["/joint_command"] == 1
    assert cli.main(["analyze", str(path)]) == 0
    assert capnotes.readouterr().out.splitlines()[-1].endswith(f"{SKIPPED} cycles of the period skipped, "
                                                             "2 steps unanswered (deadline misses)")


def _at(k):
    """The stamp of the loop's step k (a kept one) and the log time after its messages."""
    ns = int(STAMPS[KS == k][0])
    return ns, ns + 300_000


NEAR = _at(500)[0] + 3 * PERIOD     # 3 cycles after step 500: no step's stamp (the jitter)
STRAYS = {  # (after step k, topic, stamp, like step k) each
    "one /wrench stamped 1e9 s": ([(500, "/wrench", 10**18, 0)], {"/wrench": [10**18]}),
    "far-future stamps": ([(500, "/wrench", EPOCH + 10**17, 0), (900, "/joint_command", EPOCH + 5 * 10**9, 0)],
                          {"/wrench": [EPOCH + 10**17], "/joint_command": [EPOCH + 5 * 10**9]}),
    "near-future stamps": ([(500, "/wrench", NEAR, 0), (500, "/commanded_pose", _at(504)[0], 0)],
                           {"/wrench": [NEAR], "/commanded_pose": [_at(504)[0]]}),
    "a stamp before the first step": ([(500, "/wrench", STAMPS[0] - 10**9, 0)], {"/wrench": [STAMPS[0] - 10**9]}),
    "a duplicate": ([(600, "/wrench", _at(600)[0], 0)], {"/wrench": [_at(600)[0]]}),
}


@pytest.mark.parametrize("case", list(STRAYS))
def test_stray_messages_leave_a_free_run_and_its_metrics_as_they_are(case, free_run, tmp_path, capnotes):
    """On the wall clock a step is the owner's (its /joint_states, or a stamp several answer topics
    carry): a stamp one answer topic alone carries, before the first step, far ahead or a few
    cycles ahead, is stray, and so is a step's second message with other values (one recorded
    ahead of the owner's step is not the step's). Left out and named; the run, its steps, its
    skipped cycles and its metrics are the clean recording's."""
    assert cli.main(["analyze", str(free_run), "--json"]) == 0
    clean = json.loads(capnotes.readouterr().out)
    clean_status = clean.pop("recording")
    strays, stamps = STRAYS[case]
    path = with_strays(free_run, tmp_path / "stray.mcap", [(_at(k)[1], t, ns, _at(like or KS[0])[0])
                                                           for k, t, ns, like in strays])
    assert cli.main(["analyze", str(path), "--json"]) == 0
    out, err = capnotes.readouterr()
    printed = json.loads(out)
    status = printed.pop("recording")
    assert json.dumps(printed, sort_keys=True) == json.dumps(clean, sort_keys=True)
    for key in ("complete", "steps", "end_s", "origin_ns", "cycles_skipped", "steps_unanswered", "steps_after_end",
                "steps_missing_by_topic"):
        assert status[key] == clean_status[key], key
    assert status["stray_messages"] == {t: len(s) for t, s in stamps.items()}
    note = stray_note(stamps)
    assert note.endswith(", ".join(f"{t} 1 (stamped {s[0] / 1e9:.6f} s)" for t, s in sorted(stamps.items())))
    assert status["stray_note"] == note and err == f"avic analyze: {path}: {note}\n"


def test_a_truncated_free_run_file_is_known_by_its_stamps(free_run, tmp_path):
    """No avic_run_end (the file was never closed), so no servo_bridge parameters: the stamps
    off the 1 ms grid tell the wall clock."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(free_run.read_bytes()[: free_run.stat().st_size // 2])
    s = series_from_mcap(cut)
    assert s["truncated"] and "nodes" not in s["metadata"].get("avic_run_end", {})
    assert s["origin_ns"] == STAMPS[0] and np.array_equal(s["t"], (s["stamp_ns"] - STAMPS[0]) / 1e9)
    status = run_log_from_mcap(cut).extra["recording"]
    end = status["end_s"]
    assert 0.2 < end < 0.8 and status["steps"] == np.count_nonzero(STAMPS - STAMPS[0] <= round(end * 1e9))
    assert status["notes"] == [f"not closed (truncated): analysed up to its last complete chunk ({end:.3f} s of "
                               "1.000 s); `avic recover` makes it a complete file"]


def test_a_free_run_that_ended_early(batch, tmp_path):
    path = tmp_path / "early.mcap"
    write_free_run(batch, path, drop={(t, k) for t in HW_TOPICS for k in KS[KS > 700].tolist()})
    status = run_log_from_mcap(path).extra["recording"]
    last = KS[KS <= 700][-1]   # 699
    end = (last * PERIOD + jitter(last) + 200_000) / 1e9
    assert status["steps_after_end"] == 0 and status["end_s"] == end
    assert status["notes"] == [f"the run ended early: its last step is at {end:.3f} s of 1.000 s "
                               f"({np.count_nonzero(KS <= 700)} steps)"]


def test_sim_time_recordings_are_read_as_before(batch):
    _, log, path = batch
    s = series_from_mcap(path)
    assert s["stamps"] is None and s["origin_ns"] == 0 and np.array_equal(s["t"], log.t)
    recorded = run_log_from_mcap(path)
    status = recorded.extra["recording"]
    assert "stamps" not in status and "cycles_skipped" not in status and status["steps"] == len(log.t)
    assert run_metrics(recorded)["real_time_factor"] == pytest.approx(run_metrics(log)["real_time_factor"])


def test_only_a_run_not_stepped_on_the_wall_clock_has_a_real_time_factor(batch, tmp_path, capnotes):
    """plant_sim free-run stamps sim time, but steps on the wall clock as servo_bridge free-run
    does: no real-time factor either, in the text or in --json (null); lockstep keeps it."""
    _, log, path = batch
    for lockstep in (True, False):
        nodes = {"plant_sim": {"lockstep": lockstep, "stop_after_s": BATCH_S, "use_sim_time": True}}
        run_file = with_strays(path, tmp_path / f"lockstep_{lockstep}.mcap",
                               end={**end_metadata(), "nodes": json.dumps(nodes)})
        assert cli.main(["analyze", str(run_file)]) == 0
        text = capnotes.readouterr().out
        assert cli.main(["analyze", str(run_file), "--json"]) == 0
        factor = json.loads(capnotes.readouterr().out)["real_time_factor"]
        if lockstep:
            assert factor == pytest.approx(float(log.t[-1]) / 1.5) and "  real-time factor     " in text
        else:
            assert factor is None and "real-time factor" not in text


# --- steps (the recorder's count too) ------------------------------------------------------------

def test_which_runs_are_stamped_on_the_wall_clock():
    off, on = [EPOCH, EPOCH + 1_100_000], [0, 1_000_000, 5_000_000]
    assert wall_clock_stamps({"servo_bridge": {"timing": "free-run"}}, on, PERIOD)    # the parameter wins
    assert not wall_clock_stamps({"servo_bridge": {"timing": "lockstep"}}, off, PERIOD)
    assert not wall_clock_stamps({"plant_sim": {"lockstep": False}}, off, PERIOD)     # sim time, free-run too
    assert not wall_clock_stamps({"avic_sim.simulator": {}}, off, PERIOD)
    assert wall_clock_stamps({}, off, PERIOD) and wall_clock_stamps(None, set(off), PERIOD)
    assert not wall_clock_stamps({}, on, PERIOD) and not wall_clock_stamps({}, off, None)
    assert not wall_clock_stamps({}, on + [2_500_000], PERIOD)   # one stray stamp off the grid: still sim time
    assert free_running({"servo_bridge": {"timing": "free-run"}}) and free_running({"plant_sim": {"lockstep": False}})
    assert not free_running({"servo_bridge": {"timing": "lockstep"}})
    assert not free_running({"plant_sim": {"lockstep": True}})
    assert not free_running({"avic_sim.simulator": {}}) and not free_running(None)


def test_run_steps_cycles_skipped_and_unreceived():
    stamps = {"/joint_states": STAMPS[STAMPS != STAMPS[5]], "/wrench": set(STAMPS[:-3].tolist()),
              "/joint_command": STAMPS[:10]}
    steps = run_steps(stamps, 1000 * PERIOD)
    assert len(steps) == STEPS and steps[-1] == STAMPS[IN_RUN][-1]   # /joint_states' lost one: from its answers
    assert steps_missing(steps, stamps)["/joint_states"] == 1 and steps_missing(steps, stamps)["/wrench"] == 0
    assert len(run_steps(stamps, None)) == len(STAMPS) and cycles_skipped(steps, PERIOD) == SKIPPED
    assert cycles_skipped(np.zeros(0, dtype=np.int64), PERIOD) == 0 and len(run_steps({}, 0)) == 0
    assert unreceived(10, int(STAMPS[20]), STAMPS[:8]) == 2 and unreceived(10, int(STAMPS[20]), STAMPS) == 0


def test_the_recorders_steps_missing():
    """On sim time: the run's steps minus the stamps received, as before. On the wall clock:
    the published steps each topic lacks; /joint_states also against servo_bridge's counter."""
    every = set(range(0, 1001 * PERIOD, PERIOD))
    grid = {"/joint_states": set(range(0, 998 * PERIOD, PERIOD)), "/wrench": every, "/joint_command": every}
    assert recorded_steps_missing(grid, {"plant_sim": {}}, PERIOD, 1001, 1000 * PERIOD) == \
        ({"/joint_states": 3, "/wrench": 0, "/joint_command": 0}, "")
    assert recorded_steps_missing(grid, {}, PERIOD, None, None) == \
        ({"/joint_states": None, "/wrench": None, "/joint_command": None}, "")

    lost = STAMPS[KS != 702]   # step 702 lost on every topic: only servo_bridge's counter shows it
    wall = {"/joint_states": set(lost[:-5].tolist()), "/wrench": set(lost.tolist()),
            "/joint_command": set(lost[lost != STAMPS[10]].tolist())}
    at = int(STAMPS[KS == 900][0]) + 100_000
    published = (int(np.count_nonzero(STAMPS <= at)), at)
    assert recorded_steps_missing(wall, NODES, PERIOD, 1001, 1000 * PERIOD) == \
        ({"/joint_states": 0, "/wrench": 0, "/joint_command": 1}, PUBLISHED)
    assert recorded_steps_missing(wall, NODES, PERIOD, 1001, 1000 * PERIOD, published) == \
        ({"/joint_states": 1, "/wrench": 0, "/joint_command": 1}, PUBLISHED)


def test_recording_status_takes_the_stamps_of_a_wall_clock_run(batch):
    sc = batch[0]
    stamps = {"/joint_states": STAMPS, "/wrench": STAMPS}
    run_md = {"nodes": NODES, "steps_missing": json.dumps({"/wrench": 360})}
    status = recording_status(None, run_md, sc, False, None, stamps=stamps)
    assert status["complete"] and (status["steps"], status["cycles_skipped"]) == (STEPS, SKIPPED)


def test_the_recorder_counts_no_stray_stamp_and_names_them():
    """A stamp that is no step of the run is no step received: never a negative miss on sim
    time, never a step the other topics lack on the wall clock; recorded_stray names them."""
    every = set(range(0, 1001 * PERIOD, PERIOD))
    stray = [10**18, 500 * PERIOD + PERIOD // 2, 1003 * PERIOD, -PERIOD]
    grid = {"/joint_states": every, "/wrench": every | set(stray), "/joint_command": every - {700 * PERIOD}}
    assert recorded_steps_missing(grid, {"plant_sim": {}}, PERIOD, 1001, 1000 * PERIOD) == \
        ({"/joint_states": 0, "/wrench": 0, "/joint_command": 1}, "")
    assert {t: s.tolist() for t, s in recorded_stray(grid, {"plant_sim": {}}, PERIOD, 1001).items()} == \
        {"/wrench": sorted(stray)}
    assert {t: s.tolist() for t, s in recorded_stray(grid, {}, PERIOD, None).items()} == {"/wrench": sorted(stray)}
    assert stray_note(recorded_stray(grid, {}, PERIOD, None), RECORDED_STRAY) == (
        "stray messages recorded as they came, counted as no step (stamped for no step of the run): "
        "/wrench 4 (stamped -0.001000, 0.500500, 1.003000, ... s)")

    run = set(STAMPS[IN_RUN].tolist())
    wall = {"/joint_states": run, "/wrench": run | {10**18, int(STAMPS[0]) - 10**9, int(STAMPS[400]) + 3 * PERIOD},
            "/joint_command": run}
    assert recorded_steps_missing(wall, NODES, PERIOD, 1001, 1000 * PERIOD) == \
        ({"/joint_states": 0, "/wrench": 0, "/joint_command": 0}, PUBLISHED)
    assert len(recorded_stray(wall, NODES, PERIOD, 1001)["/wrench"]) == 3


def test_the_steps_of_a_sim_time_run_end_where_the_recording_shows_them():
    """Up to the last step two topics carry, then the owner's unanswered steps one by one (the
    chain went silent at 0.301 s), at most the run's end; a stamp beyond: none of them."""
    js = list(range(0, 302 * PERIOD, PERIOD)) + [305 * PERIOD, 10**15]
    wrench = list(range(0, 301 * PERIOD, PERIOD)) + [310 * PERIOD, 2 * 10**15]
    steps = sim_time_steps({"/joint_states": js, "/wrench": wrench}, PERIOD, 1000 * PERIOD)
    assert steps.tolist() == list(range(0, 302 * PERIOD, PERIOD))
    assert sim_time_steps({"/joint_states": js, "/wrench": wrench}, PERIOD, 200 * PERIOD)[-1] == 200 * PERIOD
    assert sim_time_steps({"/wrench": wrench}, PERIOD, None).tolist() == wrench   # one topic: its stamps


CAUSE = "FAULT: drive 2: EMCY 0x8611 following error; drives quick-stopped"
FAULT_K, END_K = 600, 800   # the chain answers up to step 600; servo_bridge's /run_end 0.5 ms after step 800's SYNC


def test_a_failed_free_run_is_judged_by_its_owners_steps_up_to_its_end(batch, tmp_path, capnotes):
    """A drive fault latched after step 600: servo_bridge quick-stops, publishing /joint_states
    with no answer, says /run_end 0.5 ms after step 800's SYNC and cycles on (its linger).
    /joint_states 500 is lost (its answers show it), 650 and 651 too (no answer shows them:
    servo_bridge's `published` counter does), 900 after the end; /wrench 551 lost; one /wrench
    of another publisher far ahead. The run's last step is 800; /joint_states misses 1 step
    that the file shows, the recorder 3 by the counter; the answer topics are counted up to
    step 600; the cycles after the end are neither steps nor stray."""
    answers = [t for t in HW_TOPICS if t != "/joint_states"]
    drop = {(t, k) for t in answers for k in KS[KS > FAULT_K].tolist()}
    drop |= {("/joint_states", k) for k in (500, 650, 651, 900)} | {("/wrench", 551)}
    got = {t: STAMPS[~np.isin(KS, [k for topic, k in drop if topic == t])] for t in HW_TOPICS if t not in UNSTAMPED}
    end_ns = _at(END_K)[0] + 500_000
    at = _at(750)[0] + 100_000                          # servo_bridge's /diagnostics before the end
    published = (int(np.count_nonzero(STAMPS <= at)), at)
    missing = {**{t: 0 for t in got}, "/joint_states": 3, "/wrench": 1}   # the recorder's: below
    path = write_free_run(batch, tmp_path / "plain.mcap", drop)
    path = with_strays(path, tmp_path / "failed.mcap", [(_at(702)[1], "/wrench", EPOCH + 10**17, STAMPS[0])],
                       run_end=(end_ns + 300_000, end_ns, CAUSE),
                       end=end_metadata(steps_missing=missing, steps_of_run=PUBLISHED, run_end_ns=str(end_ns),
                                        run_failed=f"servo_bridge: {CAUSE}"))
    assert cli.main(["analyze", str(path), "--json"]) == 3
    out, err = capnotes.readouterr()
    status = json.loads(out)["recording"]
    steps = int(np.count_nonzero(KS <= END_K)) - 2      # less 650 and 651, which no topic has
    end_s = (int(_at(END_K)[0]) - int(STAMPS[0])) / 1e9
    notes = [f"the run failed: servo_bridge: {CAUSE}",
             f"the run ended early: its last step is at {end_s:.3f} s of 1.000 s ({steps} steps)",
             f"steps of the run are missing (of its {steps} steps, the stamps the owner published, up to "
             f"{end_s:.3f} s): /joint_states 1, /wrench 1",
             "the recorder missed steps: /joint_states 3, /wrench 1"]
    stray = stray_note({"/wrench": [EPOCH + 10**17]})
    assert status["notes"] == notes and status["stray_note"] == stray
    assert err == "".join(f"avic analyze: {path}: {line}\n" for line in notes + [stray])
    assert (status["steps"], status["end_s"]) == (steps, end_s)
    assert status["steps_after_end"] == np.count_nonzero(KS > END_K) - 1   # less 900
    assert status["steps_unanswered"] == np.count_nonzero((KS > FAULT_K) & (KS <= END_K)) - 2
    assert len(run_log_from_mcap(path).t) == np.count_nonzero(KS <= FAULT_K) - 1   # less /wrench 551

    # the recorder, from the stamps it received (the stray one included): the same count; a
    # `published` counter read after the end counts the linger's losses too: not taken
    got["/wrench"] = np.r_[got["/wrench"], EPOCH + 10**17]
    assert recorded_steps_missing(got, NODES, PERIOD, 1001, 1000 * PERIOD, published, end_ns) == (missing, PUBLISHED)
    late = _at(1100)[0]
    assert recorded_steps_missing(got, NODES, PERIOD, 1001, 1000 * PERIOD, (np.count_nonzero(STAMPS <= late), late),
                                  end_ns)[0]["/joint_states"] == 1
    assert {t: s.tolist() for t, s in recorded_stray(got, NODES, PERIOD, 1001, end_ns).items()} == \
        {"/wrench": [EPOCH + 10**17]}
