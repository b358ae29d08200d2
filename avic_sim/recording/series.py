"""A recorded run for analysis: its time series (series_from_mcap, one streaming pass of the
fast scanner, avic_sim.recording.scan), its RunLog (run_log_from_mcap: the input of
run_metrics() and the figures, as for a batch run), and whether the file holds the whole run
(recording_status: closed, no corrupt chunk, every step up to the run's last, expected_end_s).

Sim-time stamps (lockstep, plant_sim, the batch) are times from the run's start as they are. A
free-run hardware run (servo_bridge timing free-run) is stamped on the wall clock (ns since the
epoch, avic_sim.recording.steps): its times count from its first step, its steps are the ones
the owner published, and the cycles its loop skipped are reported apart, as deadline misses.
A failed run (its owner's /run_end at level ERROR) ends at that /run_end, its steps the owner's
up to it (steps.failed_end)."""
from __future__ import annotations

import dataclasses
import json
from typing import Iterable

import numpy as np

from avic_control.scenario import build_arm
from avic_control.timebase import period_ns_of
from avic_ros.topics import RUN_END
from avic_sim.recording.metadata import QUEUE_OVERFLOW, RUN_STOPPED, parse_run_metadata, scenario_from_metadata
from avic_sim.recording.reader import CorruptChunk
from avic_sim.recording.scan import FastScan
from avic_sim.recording.steps import (CLOCK_TOPIC, OWNER_TOPIC, PUBLISHED, RUN_END_NS, RunEnd, cycles_skipped,
                                     failed_end, free_running, known_steps, run_steps, step_messages, steps_missing,
                                     steps_of_run, stray_note, unanswered, wall_clock_stamps)
from avic_sim.run_log import RunLog


SERIES_TOPICS = ("/wrench", "/impedance_controller/desired_wrench", "/joint_states", "/impedance_controller/psi",
                 "/impedance_controller/mode", "/commanded_pose", "/joint_command", "/ft_sensor/raw")
STEP_TOPICS = ("/joint_states", "/wrench", "/impedance_controller/desired_wrench", "/impedance_controller/psi",
               "/commanded_pose", "/joint_command")
"""The stamped topics of SERIES_TOPICS that carry every step of a run on hardware too: the steps
of a wall-clock run are their stamps (steps.run_steps). Not /ft_sensor/raw: only the simulated
sensor publishes it."""
ERROR_LEVEL = 2
"""diagnostic_msgs/DiagnosticStatus ERROR: the level of a failed run's /run_end."""
ROW_KEYS = ("t", "stamp_ns", "received_ns", "wrench", "raw_wrench", "f_d", "psi", "x_c", "q", "qd", "effort", "q_cmd",
            "mode")
"""The keys of series_from_mcap with one row per step."""


def _same_rows(cols: dict, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether message a[i] of a topic's columns carries the same values as message b[i] (its
    stamp and receive time aside; NaN equals NaN)."""
    same = np.ones(len(a), dtype=bool)
    for key, values in cols.items():
        if key in ("received_ns", "stamp_ns"):
            continue
        x, y = values[a].reshape(len(a), -1), values[b].reshape(len(b), -1)
        eq = x == y
        if x.dtype.kind == "f":
            eq |= np.isnan(x) & np.isnan(y)
        same &= eq.all(axis=1)
    return same


def _steps_only(by_topic: dict, steps: np.ndarray) -> dict:
    """Each stamped topic's columns reduced to one message per step of the run (`steps`), sorted
    by stamp (steps.step_messages, the owner's topic first: it tells when the owner reached each
    step); returns the stray messages' stamps ({topic: stamps, in file order}): those stamped
    for no step, and a step's other messages that differ from the one kept (not a resend)."""
    stray = {}
    owner = None
    for topic in sorted(by_topic, key=lambda t: t != OWNER_TOPIC):
        cols = by_topic[topic]
        s, log = cols.get("stamp_ns"), cols["received_ns"]
        if s is None:
            continue
        kept, extra, off = step_messages(s, log, steps, owner, own=topic == OWNER_TOPIC)
        if len(extra):
            of = kept[np.searchsorted(s[kept], s[extra])]
            off = np.sort(np.r_[off, extra[~_same_rows(cols, extra, of)]])
        if len(off):
            stray[topic] = s[off]
        if len(kept) != len(s) or np.any(kept != np.arange(len(s))):
            by_topic[topic] = {key: values[kept] for key, values in cols.items()}
        if topic == OWNER_TOPIC:
            owner = (by_topic[topic]["stamp_ns"], by_topic[topic]["received_ns"])
    return stray


def _align_stamped(ref_ns: np.ndarray, cols: dict, key: str, width: int) -> np.ndarray:
    """Rows of cols[key] (one message per stamp, sorted: _steps_only) whose stamp equals each
    reference stamp (NaN where missing)."""
    out = np.full((len(ref_ns), width), np.nan)
    if key not in cols or not len(cols.get("stamp_ns", ())):
        return out
    values = np.asarray(cols[key], dtype=float)
    values = values[:, None] if values.ndim == 1 else values
    cols_n = min(width, values.shape[1])
    if cols_n == 0:
        return out
    stamps = cols["stamp_ns"]
    if len(stamps) == len(ref_ns) and np.array_equal(stamps, ref_ns):
        out[:, :cols_n] = values[:, :cols_n]  # one message per step, as the batch writes
        return out
    i = np.minimum(np.searchsorted(stamps, ref_ns), len(stamps) - 1)
    hit = stamps[i] == ref_ns
    out[hit, :cols_n] = values[i[hit], :cols_n]
    return out


def _failed_end_ns(cols: dict | None) -> int | None:
    """The stamp of a failed run's /run_end (the first at level ERROR, in file order; its
    owner's clock) from its columns; None: the file has none."""
    if cols is None or "level" not in cols or "stamp_ns" not in cols:
        return None
    error = np.flatnonzero(cols["level"] == ERROR_LEVEL)
    return int(cols["stamp_ns"][error[0]]) if len(error) else None


def _last_step_ns(run: dict, scenario) -> int | None:
    """The stamp of a sim-time run's last step (expected_end_s); None: no end, or no scenario."""
    expected = None if scenario is None else expected_end_s(run, scenario)
    return None if expected is None else (scenario.steps_in(expected) - 1) * scenario.period_ns


def series_from_mcap(path, topics: Iterable[str] = SERIES_TOPICS) -> dict:
    """The time series of a recorded run, one row per step of the run /wrench has (one
    streaming pass).

    t (N,) s from the /wrench stamps: t = seconds(stamp) on sim time; on the wall clock
    (steps.wall_clock_stamps: servo_bridge's timing free-run) t = seconds(stamp - origin_ns),
    origin_ns the run's first step (the first /joint_states stamp, or an earlier answer's if the
    recorder lost it: the origin the nodes count from, AvicNode.run_ns), so t[0] = 0 as on sim
    time when the first step has its /wrench (later when the chain left the first steps
    unanswered, e.g. before the first fresh F/T sample), with the loop's jitter and gaps where
    it skipped cycles. wrench (N, 6) /wrench;
    raw_wrench (N, 6) /ft_sensor/raw; f_d (N, 2) /impedance_controller/desired_wrench; q, qd, effort
    (N, n) /joint_states; q_cmd (N, n) /joint_command; x_c (N, 2) /commanded_pose; psi (N, 2);
    all matched to the /wrench stamp (NaN where a step is missing). mode (N,) str:
    /impedance_controller/mode carries no stamp, so each step takes the first mode logged at or
    after its /wrench message. Also stamp_ns, received_ns, metadata {name: {key: value}}, run
    (parse_run_metadata), scenario (scenario_from_metadata; None without avic_run), counts
    (messages per topic in the file), truncated (no summary: the file was not closed) and
    corrupt (the first chunk that failed its CRC, a CorruptChunk, or None): the series stop
    before it. origin_ns (0 on sim time) and stamps: on the wall clock {topic: sorted stamps}
    of STEP_TOPICS, the run's steps for recording_status; None on sim time.

    Only the run's steps count (steps.steps_of_run: on sim time up to its last step,
    expected_end_s; on the wall clock the owner's): stray (steps.stray_note) holds {topic:
    stamps, in file order} of the messages of each stamped topic left out, stamped for no step
    of the run or a step's second message that differs from the one kept (steps.step_messages:
    the first recorded once the owner was at that step); a step resent as it was is no stray.
    run_end: of a failed run whose file has its /run_end (at level ERROR), steps.failed_end
    (its steps end there; on sim time /clock shows the owner's steps too, those whose
    /joint_states the recorder lost: after a fault no answer does); None otherwise. The rows
    of a failed run's steps after its end (its owner's cycles after /run_end) are kept, as on
    the wall clock; run_log_from_mcap leaves them out.
    """
    topics = tuple(topics)
    scan = FastScan(topics + (RUN_END, CLOCK_TOPIC)).scan(path)
    by_topic = {}
    for cid in list(scan.columns):
        col = scan.columns.pop(cid)
        by_topic[col.topic] = col.columns()
    end_ns = _failed_end_ns(by_topic.get(RUN_END))
    apart = {t: by_topic.pop(t, {}) for t in (RUN_END, CLOCK_TOPIC) if t not in topics}   # not series topics
    clock = {CLOCK_TOPIC: apart[CLOCK_TOPIC]["stamp_ns"]} if "stamp_ns" in apart.get(CLOCK_TOPIC, {}) else {}
    wrench = by_topic.get("/wrench")
    if wrench is None or not len(wrench.get("stamp_ns", ())):
        before = f" before its {scan.corrupt}" if scan.corrupt else ""
        raise ValueError(f"{path}: no /wrench messages{before}; cannot build the run's time series")
    run = parse_run_metadata(scan.metadata)
    scenario = scenario_from_metadata(run) if run.get("scenario_raw") or run.get("scenario") else None
    period = scenario.period_ns if scenario is not None else \
        period_ns_of(run["control_period_s"]) if run.get("control_period_s") else None
    owner = by_topic.get(OWNER_TOPIC, {}).get("stamp_ns", wrench["stamp_ns"])
    wall = wall_clock_stamps(run.get("nodes"), owner, period)
    stamped = {t: c["stamp_ns"] for t, c in by_topic.items() if "stamp_ns" in c and (t in STEP_TOPICS or not wall)}
    last_ns = _last_step_ns(run, scenario)
    end = None
    if end_ns is None or wall:
        stray = _steps_only(by_topic, steps_of_run(stamped, wall, period, None if wall else last_ns))
    else:
        end = failed_end({**stamped, **clock}, False, period, end_ns, last_ns)
        stray = _steps_only(by_topic, known_steps(end))
    wrench = by_topic["/wrench"]
    if not len(wrench["stamp_ns"]):
        raise ValueError(f"{path}: no /wrench message is stamped for a step of the run; cannot build its time series")
    ref = wrench["stamp_ns"]
    n_joints = 0
    js = by_topic.get("/joint_states", {})
    if "position" in js:
        n_joints = js["position"].reshape(len(js["received_ns"]), -1).shape[1]
    stamps, origin = None, 0
    if wall:
        none = np.zeros(0, dtype=np.int64)
        stamps = {t: by_topic.get(t, {}).get("stamp_ns", none) for t in STEP_TOPICS if t in topics}
        origin = int(run_steps(stamps, None)[0])
        if end_ns is not None:
            end = failed_end(stamps, True, period, end_ns, last_ns)
    out = {
        "t": ref / 1e9 if stamps is None else (ref - origin) / 1e9,  # avic_control.loop.seconds()
        "stamp_ns": ref,
        "received_ns": wrench["received_ns"],
        "wrench": np.asarray(wrench["w"], dtype=float),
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
    if len(mode.get("received_ns", ())):
        order = np.argsort(mode["received_ns"], kind="stable")
        m_log, m_val = mode["received_ns"][order], mode["data"][order]
        i = np.minimum(np.searchsorted(m_log, out["received_ns"], side="left"), len(m_log) - 1)
        out["mode"] = np.asarray(m_val[i], dtype=str)
    else:
        out["mode"] = np.full(len(ref), "", dtype=str)
    out["metadata"] = scan.metadata
    out["run"], out["scenario"], out["stray"], out["run_end"] = run, scenario, stray, end
    out["origin_ns"], out["stamps"] = origin, stamps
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


def _end_notes(run: dict, corrupt: CorruptChunk | None, truncated: bool, end_s: float, expected: float | None,
               early: str | None) -> list[str]:
    """The notes on how the run and its file ended (recording_status, wall_clock_status): the
    run failed; a corrupt chunk, else not closed, else stopped (metadata.RUN_STOPPED), else ended
    early (`early`: its step count, or None when it did not)."""
    of = "" if expected is None else f" of {expected:.3f} s"
    notes = [f"the run failed: {run['run_failed']}"] if run.get("run_failed") else []
    if corrupt is not None:
        notes.append(f"{corrupt}; analysed up to it ({end_s:.3f} s{of}); `avic recover` rewrites the "
                     "file without it, keeping the valid chunks after it")
    elif truncated:
        notes.append(f"not closed (truncated): analysed up to its last complete chunk ({end_s:.3f} s{of}); "
                     "`avic recover` makes it a complete file")
    elif run.get(RUN_STOPPED):
        notes.append(f"the run was stopped ({run[RUN_STOPPED]}): its last step is at {end_s:.3f} s{of}"
                     + (f" {early}" if early else ""))
    elif early is not None:
        notes.append(f"the run ended early: its last step is at {end_s:.3f} s{of} {early}")
    overflow = queue_overflow(run)
    if overflow:
        notes.append(f"the recorder's queue was full: {sum(overflow.values())} messages not recorded ("
                     + ", ".join(f"{k} {v}" for k, v in sorted(overflow.items())) + ")")
    return notes


def queue_overflow(run: dict) -> dict:
    """avic_run_end queue_overflow: {topic: messages a composed recorder's full queue lost}."""
    return {k: v for k, v in json.loads(run.get(QUEUE_OVERFLOW) or "{}").items() if v}


def _recorder_missing(run: dict) -> dict:
    """avic_run_end steps_missing, the topics that missed steps (a recorder before stray stamps
    were told apart counted one as a negative miss: none)."""
    return {k: v for k, v in json.loads(run.get("steps_missing") or "{}").items() if v and v > 0}


def recording_status(t, run: dict, scenario, truncated: bool, corrupt: CorruptChunk | None,
                     stamps: dict | None = None, stray: dict | None = None, run_end: RunEnd | None = None) -> dict:
    """Whether a recording holds its whole run, and if not why (`notes`, one sentence each).

    complete: the run's owner did not end it as failed (avic_run_end run_failed, from /run_end),
    nor a signal before its end (run_stopped), the file was closed, no chunk is corrupt, its
    last /wrench step is the run's last (expected_end_s), no step is missing from /wrench up to it, the recorder (avic_run_end
    steps_missing) missed no step on any topic and a composed recorder's queue took every
    message (avic_run_end queue_overflow, reported as queue_overflow {topic: count}).

    stamps: a wall-clock run's {topic: stamps} (series_from_mcap's `stamps`; None on sim time,
    where step k is k x period): see wall_clock_status. stray: series_from_mcap's `stray`
    ({topic: stamps} of the messages left out as no step of the run, avic_sim.recording.steps),
    reported as stray_messages ({topic: count}) and stray_note (one line; "" without any),
    never as incomplete.
    run_end: a failed run's end (series_from_mcap's `run_end`, steps.failed_end): the run's last
    step is RunEnd.last_ns, not its last /wrench (end_s, and `steps` the /wrench rows up to it),
    /wrench misses a step only up to the last one the chain answered, the steps after the end
    (its owner's cycles after /run_end) are counted (steps_after_end), not incomplete, and the
    recorder's steps_missing is taken only if it counted up to the end too (steps.RUN_END_NS; a
    recorder before that counted the whole duration)."""
    stray = stray or {}
    found = {"stray_messages": {k: len(v) for k, v in sorted(stray.items())}, "stray_note": stray_note(stray)}
    if stamps is not None:
        return {**wall_clock_status(run, scenario, truncated, corrupt, stamps, run_end), **found}
    period = scenario.period_ns
    expected = expected_end_s(run, scenario)
    expected_steps = None if expected is None else scenario.steps_in(expected)
    if run_end is None:
        end_ns = answered_ns = round(float(t[-1]) * 1e9)
        steps = len(t)
        upto = answered = round(end_ns / period) + 1  # steps 0..upto-1 end at the last recorded one
        gap = max(upto - steps, 0)
        recorder, after = _recorder_missing(run), 0
    else:   # a failed run
        ns = np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)
        end_ns, answered_ns = run_end.last_ns, run_end.answered_ns
        steps, upto = int(np.count_nonzero(ns <= end_ns)), end_ns // period + 1
        answered = 0 if answered_ns is None else answered_ns // period + 1
        gap = 0 if answered_ns is None else max(answered - int(np.count_nonzero(ns <= answered_ns)), 0)
        recorder, after = _recorder_missing(run) if RUN_END_NS in run else {}, len(run_end.after)
    early = expected_steps is not None and upto < expected_steps
    notes = _end_notes(run, corrupt, truncated, end_ns / 1e9, expected,
                       f"({upto} of {expected_steps} steps)" if early else None)
    if gap:
        notes.append(f"{gap} of the {answered} steps up to {answered_ns / 1e9:.3f} s are missing from /wrench")
    if recorder:
        notes.append("the recorder missed steps: " + ", ".join(f"{k} {v}" for k, v in sorted(recorder.items())))
    return {"complete": not notes, "end_s": end_ns / 1e9, "expected_end_s": expected, "steps": steps,
            "expected_steps": expected_steps, "steps_missing": gap, "recorder_steps_missing": recorder,
            "truncated": truncated, "corrupt_chunk": None if corrupt is None else corrupt._asdict(), "notes": notes,
            "steps_after_end": after, "queue_overflow": queue_overflow(run), **found}


def wall_clock_status(run: dict, scenario, truncated: bool, corrupt: CorruptChunk | None, stamps: dict,
                      run_end: RunEnd | None = None) -> dict:
    """recording_status of a run stamped on the wall clock (servo_bridge timing free-run).

    Its steps are the stamps the owner published (steps.run_steps over `stamps`, {topic:
    stamps} of series.STEP_TOPICS), from the first (origin_ns; end_s counts from it) to the
    first at or after expected_end_s, the step on which the owner ended the run (in a truncated
    file or before a corrupt chunk: the last step every topic has). complete as
    recording_status, with the steps counted on those instead of a k x period grid: no topic
    lacks one of them (steps_missing_by_topic; steps_missing: /wrench's), and the recorder's
    avic_run_end steps_missing is taken only if it counted the same way (steps_of_run
    "published"; a recorder before that counted duration / period, meaningless here).
    The cycles of the period grid the loop skipped (cycles_skipped: deadline misses), the steps
    the chain answered on none of its topics (steps_unanswered: its misses, e.g. an F/T
    dropout; steps.unanswered) and the steps after the end (steps_after_end: the nodes'
    linger) are reported, not incomplete.
    run_end: a failed run's end (steps.failed_end over the same stamps): its steps are
    RunEnd.steps, up to its /run_end; the answer topics miss a step only up to the last one the
    chain answered; the recorder's count is taken only if it counted so too (steps.RUN_END_NS).
    expected_steps is the number of cycles a loop holding every deadline runs (Scenario.steps_in).
    """
    period = scenario.period_ns
    expected = expected_end_s(run, scenario)
    expected_steps = None if expected is None else scenario.steps_in(expected)
    every = run_steps(stamps, None)
    steps = run_steps(stamps, None if expected is None else (expected_steps - 1) * period) if run_end is None \
        else run_end.steps
    after = len(every) - len(steps)
    if truncated or corrupt is not None:   # the file ends within a step: up to the last one every topic has
        steps = steps[steps <= min(int(s[-1]) for s in stamps.values() if len(s))]
    origin = int(steps[0])
    end_s = (int(steps[-1]) - origin) / 1e9
    missing = steps_missing(steps, stamps, None if run_end is None else run_end.answered_ns)
    lacking = {k: v for k, v in missing.items() if v}
    recorder = {}
    if run.get("steps_of_run") == PUBLISHED and (run_end is None or RUN_END_NS in run):
        recorder = _recorder_missing(run)
    early = expected is not None and (not after or run_end is not None) and \
        end_s < (expected_steps - 1) * period / 1e9
    notes = _end_notes(run, corrupt, truncated, end_s, expected, f"({len(steps)} steps)" if early else None)
    if lacking:
        notes.append(f"steps of the run are missing (of its {len(steps)} steps, the stamps the owner published, "
                     f"up to {end_s:.3f} s): " + ", ".join(f"{k} {v}" for k, v in sorted(lacking.items())))
    if recorder:
        notes.append("the recorder missed steps: " + ", ".join(f"{k} {v}" for k, v in sorted(recorder.items())))
    return {"complete": not notes, "end_s": end_s, "expected_end_s": expected, "steps": len(steps),
            "expected_steps": expected_steps, "steps_missing": missing.get("/wrench", 0),
            "recorder_steps_missing": recorder, "truncated": truncated,
            "corrupt_chunk": None if corrupt is None else corrupt._asdict(), "notes": notes,
            "stamps": "wall clock", "origin_ns": origin, "steps_missing_by_topic": missing,
            "cycles_skipped": cycles_skipped(steps, period), "steps_unanswered": len(unanswered(steps, stamps)),
            "steps_after_end": after, "queue_overflow": queue_overflow(run)}


def run_log_from_mcap(path):
    """A RunLog of a recorded run (batch or ROS), for run_metrics() and figure_series(): the
    same code that writes metrics.json and the figures of `avic sim --out`.

    x and manipulability come from q through the scenario's arm (PlanarArm.tool_kinematics, the
    batch's own); columns a recording does not carry (f_tool_true, k_e, and any
    RunLog field added later) are NaN. wall_time_s is the recorded one (0 if unknown); free_run:
    the run was stamped on the wall clock, or its owner stepped on it (steps.free_running).
    A wall-clock run (free-run hardware) and a failed run keep their rows up to the run's last
    step (recording_status end_s): the ones after it are the nodes' linger, which a complete
    sim-time run does not have."""
    s = series_from_mcap(path)
    run = s["run"]
    scenario = s["scenario"] or scenario_from_metadata(run)
    status = recording_status(s["t"], run, scenario, s["truncated"], s["corrupt"], stamps=s["stamps"], stray=s["stray"],
                              run_end=s["run_end"])
    if s["stamps"] is not None or s["run_end"] is not None:
        n = int(np.searchsorted(s["t"], status["end_s"], side="right"))
        s.update({key: s[key][:n] for key in ROW_KEYS})
    x, w = build_arm(scenario).tool_kinematics(s["q"])
    n = len(s["t"])
    given = {
        "scenario": scenario, "controller": run.get("controller") or "unknown", "ik": run.get("ik") or "unknown",
        "t": s["t"], "q": s["q"], "qd": s["qd"], "effort": s["effort"], "q_cmd": s["q_cmd"], "x": x,
        "x_c": s["x_c"], "wrench": s["wrench"], "f_d": s["f_d"], "psi": s["psi"], "mode": s["mode"],
        "raw_wrench": s["raw_wrench"], "manipulability": w, "wall_time_s": float(run.get("wall_time_s") or 0.0),
        "free_run": s["stamps"] is not None or free_running(run.get("nodes")),
        "extra": {"source": str(path), "metadata": s["metadata"], "run": run, "counts": s["counts"],
                  "recording": status},
    }
    kwargs = {}
    for f in dataclasses.fields(RunLog):
        if f.name in given:
            kwargs[f.name] = given[f.name]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs[f.name] = np.full(n, np.nan)
    return RunLog(**kwargs)
