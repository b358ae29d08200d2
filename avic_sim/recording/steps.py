"""The steps of a recorded run and which of them each topic lacks: one definition for the
recorder (its avic_run_end steps_missing) and the analysis (series.recording_status).

Every message of a step is stamped with the step's time (avic_ros.topics), on one of two
time bases:
- sim time: step k is stamped k x period_ns from 0 (plant_sim, lockstep or free-run;
  servo_bridge with timing lockstep; the batch). The run's steps are 0..n-1 (Scenario.steps),
  whether or not they arrived, up to the last the recording shows (sim_time_steps), and a step
  missing from the file is a recording loss.
- the wall clock (servo_bridge with timing free-run): each step is stamped with the wall clock
  (ns since the epoch) at its SYNC, and a cycle the loop did not make (a deadline miss) has no
  step at all. The steps of the run are then the stamps the owner published, as far as the
  recording shows them (run_steps): the stamps on /joint_states and those at least two of the
  chain's topics carry (each answers a /joint_states stamp, so a /joint_states message the
  recorder lost still shows; owned_stamps), counted from the first (the origin every node
  counts from, AvicNode.run_ns).
  The cycles of the period grid without a step (cycles_skipped) are the loop's deadline misses,
  not losses of the recording; so are the steps the chain answered on none of its topics
  (unanswered: a node skipped them, e.g. ft_sensor_driver on an F/T dropout). A loss of the
  recording is a step one topic lacks where another answer topic has it (steps_missing).

A message stamped for no step of the run is stray (another publisher, a replay, a clock gone
wrong): on sim time, one off the period grid, before step 0 or after the run's last step; on
the wall clock, one whose stamp a single answer topic alone carries (the owner published no such
step, owned_stamps). It is left out of the run's steps: it never extends the run, never counts
as a missed step, and the analysis leaves it out of the series (stray_stamps, stray_note).
A second message of a step on one topic is a resend when it repeats the first (the owner
resends an unanswered step, the chain answers a resend again from its cache) and stray when
it differs; step_messages says which message of a step counts.

A failed run (its owner ended it on /run_end at level error: a latched fault, a node gone
silent) ends where its owner says, at the stamp of its /run_end, on the owner's own clock (sim
time in lockstep, the wall clock in free-run; AvicNode.announce_end). Its steps are the owner's
up to that end (failed_end): after a latched fault the owner goes on cycling (servo_bridge's
quick stop) and publishes those steps with no answer, and it goes on for a moment after its
/run_end (FAULT_LINGER_S); the steps after the end (RunEnd.after) are neither the run's nor
stray. On sim time the owner's steps are those its topics carry, /joint_states and /clock
(SIM_OWNER_TOPICS: a /joint_states the recorder lost still shows on /clock), or at least two
topics; after the end, the ones that follow it one by one. A step is missing up to the run's
end on the owner's topics, and on the answer topics up to the last step the chain answered
(RunEnd.answered_ns: after a fault the chain is not expected to answer). A complete run ends
where it was started to end (its /run_end stamp, the owner node's clock reading, may lag the
steps its loop made).
"""
from __future__ import annotations

from typing import Iterable, NamedTuple

import numpy as np

SIM_TIME_OWNERS = ("plant_sim", "avic_sim.simulator")
"""Owners of the steps that always stamp sim time (in the run metadata's `nodes`)."""
PUBLISHED = "published"
"""avic_run_end `steps_of_run` of a wall-clock run: steps_missing counts against the steps the
owner published (run_steps), not against duration / period (absent: the period grid)."""


def _array(stamps: Iterable[int]) -> np.ndarray:
    if isinstance(stamps, np.ndarray):
        return stamps.astype(np.int64, copy=False)
    return np.fromiter(stamps, dtype=np.int64)


def free_running(nodes: dict | None) -> bool:
    """Whether a run's owner stepped on a timer of the wall clock (servo_bridge timing free-run,
    plant_sim lockstep false), as its parameters in `nodes` ({node: {parameter: value}}, as
    avic_run_end holds them) say; False when they say lockstep, or nothing (the batch). Such a
    run keeps the wall clock's pace by construction: it has no real-time factor."""
    nodes = nodes or {}
    return (nodes.get("servo_bridge") or {}).get("timing") == "free-run" or \
        (nodes.get("plant_sim") or {}).get("lockstep") is False


def wall_clock_stamps(nodes: dict | None, stamps: Iterable[int] = (), period_ns: int | None = None) -> bool:
    """Whether a run's steps are stamped on the wall clock: servo_bridge's `timing` parameter
    is free-run (in `nodes`, {node: {parameter: value}}, as avic_run_end holds them); plant_sim
    and the batch always stamp sim time. Without the owner's parameters (a file that was never
    closed, an owner that did not answer the recorder's request), whether most of `stamps` are
    off the k x period_ns grid (a wall-clock stamp is on it one time in period_ns; a stray one
    does not make a sim-time run wall-clock)."""
    nodes = nodes or {}
    bridge = nodes.get("servo_bridge") or {}
    if "timing" in bridge:
        return bridge["timing"] == "free-run"
    if any(name in nodes for name in SIM_TIME_OWNERS) or not period_ns:
        return False
    stamps = _array(stamps)
    return 2 * int(np.count_nonzero(stamps % period_ns)) > len(stamps)


OWNER_TOPIC = "/joint_states"
"""The owner's topic: every other stamped topic answers one of its steps."""
CLOCK_TOPIC = "/clock"
SIM_OWNER_TOPICS = (OWNER_TOPIC, CLOCK_TOPIC)
"""The topics the owner of a sim-time run publishes at each of its steps, answered or not
(plant_sim, servo_bridge in lockstep); every other stamped topic is an answer of the chain's."""
RUN_END_NS = "run_end_ns"
"""avic_run_end key: the /run_end stamp (ns) of a failed run up to which the recorder counted
steps_missing, or of a stopped run's (metadata.RUN_STOPPED) last step every topic held (absent:
counted as for a complete run, duration / period)."""
NO_STAMP = np.iinfo(np.int64).min
"""When the owner reached a step it has no message of: before any receive time."""
STRAY_LISTED = 3
"""The stamps of each topic's first stray messages a stray_note names."""


def _unique(stamps: Iterable[int]) -> np.ndarray:
    """The stamps sorted and unique (as they are when already increasing: a recording's usually
    are; numpy's unique hashes even these)."""
    a = _array(stamps)
    if len(a) < 2 or bool(np.all(a[1:] > a[:-1])):
        return a
    a = np.sort(a)
    return a[np.r_[True, a[1:] != a[:-1]]]


def in_steps(steps: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Which of `stamps` are in `steps` (sorted, unique), by binary search."""
    if not len(steps):
        return np.zeros(len(stamps), dtype=bool)
    i = np.minimum(np.searchsorted(steps, stamps), len(steps) - 1)
    return steps[i] == stamps


def _same(parts: list[np.ndarray]) -> bool:
    """Whether `parts` are one (or none), or all equal: every topic has every step."""
    return len(parts) < 2 or all(np.array_equal(parts[0], p) for p in parts[1:])


def _shared(parts: list[np.ndarray]) -> np.ndarray:
    """The stamps (sorted) that at least two of `parts` (each unique) carry; with one part, its."""
    if _same(parts):
        return parts[0] if parts else np.zeros(0, dtype=np.int64)
    every = np.sort(np.concatenate(parts))
    return _unique(every[1:][every[1:] == every[:-1]])


def owned_stamps(stamps: dict) -> np.ndarray:
    """The stamps (sorted, unique) of a wall-clock run's steps, from the stamps of its stamped
    topics ({topic: stamps}): those of the owner's topic (OWNER_TOPIC: the steps it published,
    answered or not), and those at least two topics carry (a step whose /joint_states the
    recorder lost still shows in its answers). A stamp one answer topic alone carries answers
    no step of the owner: a stray message. With one topic only, its stamps."""
    parts = {t: _unique(s) for t, s in stamps.items()}
    shared = _shared(list(parts.values()))
    return shared if OWNER_TOPIC not in parts else _unique(np.concatenate([parts[OWNER_TOPIC], shared]))


def sim_time_steps(stamps: dict, period_ns: int, last_ns: int | None) -> np.ndarray:
    """The steps (sorted ns stamps k x period_ns, k = 0, 1, ...) of a sim-time run that its
    stamped topics carry ({topic: stamps}; a step no topic has is a step of the run too, missing
    everywhere), up to its last step as the recording shows it: the last stamp on the grid at
    least two topics carry (every step has the owner's message and its answers: a message on one
    topic alone does not extend the run), then the owner's steps that follow it one by one
    (steps it published that the chain left unanswered), at most last_ns (the step on which the
    owner ends the run; None: no end)."""
    parts = {}
    for topic, s in stamps.items():
        s = _unique(s)
        parts[topic] = s[(s >= 0) & (s % period_ns == 0) & ((s <= last_ns) if last_ns is not None else True)]
    if not parts:
        return np.zeros(0, dtype=np.int64)
    shared = _shared(list(parts.values()))
    last = int(shared[-1]) if len(shared) else -period_ns
    owner = parts.get(OWNER_TOPIC, shared[:0])
    after = owner[owner > last]   # sorted on the grid: after the first gap, none follows one by one
    last += period_ns * int(np.count_nonzero(after == last + period_ns * np.arange(1, len(after) + 1)))
    every = list(parts.values())
    every = every[0] if _same(every) else _unique(np.concatenate(every))
    return every[:np.searchsorted(every, last, side="right")]


def run_steps(stamps: dict, stop_ns: int | None) -> np.ndarray:
    """The steps (sorted ns stamps) of a wall-clock run from the stamps of its stamped topics
    ({topic: stamps}): owned_stamps, from the first up to and including the first step at or
    after stop_ns from it, the step on which the owner ended the run (later ones are the
    nodes' linger after their end, LINGER_S); None: every step."""
    steps = owned_stamps(stamps)
    if stop_ns is not None and len(steps):
        steps = steps[:np.searchsorted(steps, steps[0] + stop_ns, side="left") + 1]
    return steps


def steps_of_run(stamps: dict, wall_clock: bool, period_ns: int | None, last_ns: int | None) -> np.ndarray:
    """Every step (sorted ns stamps) of a run from the stamps of its stamped topics: on the
    wall clock (or without a period) owned_stamps, the steps after the run's end (the nodes'
    linger) included; on sim time sim_time_steps up to last_ns."""
    if wall_clock or not period_ns:
        return owned_stamps(stamps)
    return sim_time_steps(stamps, period_ns, last_ns)


class RunEnd(NamedTuple):
    """Where a failed run ended (failed_end), from the stamps of its stamped topics: stamp_ns,
    its /run_end stamp on the owner's clock; last_ns, its last step (on sim time the step of
    stamp_ns, at most the run's last; on the wall clock the last step at or before it);
    answered_ns, the last step the chain answered (last_answered; None: none); steps, the run's
    steps (sorted ns stamps) up to last_ns; after, the owner's steps after it (its cycles after
    /run_end)."""

    stamp_ns: int
    last_ns: int
    answered_ns: int | None
    steps: np.ndarray
    after: np.ndarray


def last_answered(steps: np.ndarray, stamps: dict) -> int | None:
    """The last of `steps` (sorted) the chain answered: the last that at least two answer topics
    (not SIM_OWNER_TOPICS) carry (one answer topic alone does not extend it; with one answer
    topic, its last); None without an answer."""
    answers = []
    for topic, s in stamps.items():
        if topic not in SIM_OWNER_TOPICS:
            s = _unique(s)
            answers.append(s[in_steps(steps, s)])
    shared = _shared(answers)
    return int(shared[-1]) if len(shared) else None


def failed_end(stamps: dict, wall_clock: bool, period_ns: int | None, end_ns: int, stop_ns: int | None) -> RunEnd:
    """The steps of a failed run whose owner stamped its /run_end end_ns, from the stamps of its
    stamped topics ({topic: stamps}); stop_ns: its last step as started (from its first, as
    run_steps takes it; None: no end).

    On the wall clock (or without a period): owned_stamps from the first up to end_ns (at least
    the first), at most run_steps up to stop_ns; after: the later owned stamps. On sim time: the
    step of end_ns on the period grid (at most stop_ns), and the grid stamps up to it that an
    owner's topic (SIM_OWNER_TOPICS) or at least two topics carry; after: those after it that
    follow it one by one (a stamp further on is stray)."""
    if wall_clock or not period_ns:
        every = owned_stamps(stamps)
        steps = run_steps(stamps, stop_ns)
        steps = steps[:max(int(np.searchsorted(steps, end_ns, side="right")), min(len(steps), 1))]
        return RunEnd(int(end_ns), int(steps[-1]) if len(steps) else int(end_ns), last_answered(steps, stamps),
                      steps, every[len(steps):])
    last = max(int(end_ns), 0) // period_ns * period_ns
    last = last if stop_ns is None else min(last, stop_ns)
    parts = {}
    for topic, s in stamps.items():
        s = _unique(s)
        parts[topic] = s[(s >= 0) & (s % period_ns == 0)]
    known = [p for t, p in parts.items() if t in SIM_OWNER_TOPICS] + [_shared(list(parts.values()))]
    known = _unique(np.concatenate(known))
    cut = int(np.searchsorted(known, last, side="right"))
    steps, later = known[:cut], known[cut:]
    follow = int(np.count_nonzero(later == last + period_ns * np.arange(1, len(later) + 1)))
    return RunEnd(int(end_ns), last, last_answered(steps, stamps), steps, later[:follow])


def known_steps(end: RunEnd) -> np.ndarray:
    """The stamps (sorted) of a failed run's steps and of its owner's after the end: no stray."""
    return np.concatenate([end.steps, end.after])


def stray_stamps(stamps: dict, steps: np.ndarray) -> dict[str, np.ndarray]:
    """{topic: its stamps that are no step of the run (`steps`, sorted), in their order} for
    each topic of `stamps` that has any."""
    out = {}
    for topic, s in stamps.items():
        s = _array(s)
        off = s[~in_steps(steps, s)]
        if len(off):
            out[topic] = off
    return out


STRAY_LEFT_OUT = "stray messages left out (stamped for no step of the run, or a step's second message that differs)"
"""How the analysis names the messages it left out (stray_note's lead)."""


def stray_note(stray: dict, lead: str = STRAY_LEFT_OUT) -> str:
    """One line naming the stray messages ({topic: their stamps (ns), in their order}) after
    `lead`: how many on each topic and the stamps of the first STRAY_LISTED; "" without any."""
    parts = []
    for topic, s in sorted(stray.items()):
        listed = ", ".join(f"{int(ns) / 1e9:.6f}" for ns in list(s)[:STRAY_LISTED])
        more = ", ..." if len(s) > STRAY_LISTED else ""
        parts.append(f"{topic} {len(s)} (stamped {listed}{more} s)")
    return f"{lead}: " + ", ".join(parts) if parts else ""


def _owner_reached(owner_stamps: np.ndarray, owner_log: np.ndarray, stamps: np.ndarray,
                   previous: bool) -> np.ndarray:
    """For each of `stamps`, the receive time (ns) of the owner's first message of that step (previous:
    of the owner's step before it); NO_STAMP where the owner has none."""
    out = np.full(len(stamps), NO_STAMP, dtype=np.int64)
    if not len(owner_stamps):
        return out
    s, log = owner_stamps, owner_log
    if len(s) > 1 and not np.all(s[1:] > s[:-1]):
        order = np.lexsort((log, s))
        s, log = s[order], log[order]
        first = np.r_[True, s[1:] != s[:-1]]
        s, log = s[first], log[first]
    i = np.searchsorted(s, stamps) - 1 if previous else np.minimum(np.searchsorted(s, stamps), len(s) - 1)
    hit = i >= 0 if previous else s[i] == stamps
    out[hit] = log[i[hit]]
    return out


def step_messages(stamps: np.ndarray, received_ns: np.ndarray, steps: np.ndarray, owner: tuple | None = None,
                  own: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which of a topic's messages (their stamps and receive times, the publish times of
    recording.run_clock, in file order) hold the run's steps (`steps`, sorted): (kept, extra,
    off) indices.

    kept, sorted by stamp: one message per step the topic has, the first (in file order)
    recorded once the owner was at that step, else the first: a message stamped a few steps
    ahead of the owner, recorded before the step's own, is not the step's (the loop drops it
    too, avic_ros.lockstep). The owner is at a step from its first message of it
    (owner: the stamps and receive times of the owner's kept messages; None: not known, the first
    is kept), for the owner's own messages (own) from its first message of the step before.
    extra: the other messages of a step (a resend, or a stray message with a step's stamp).
    off: the messages stamped for no step of the run."""
    stamps, received_ns = _array(stamps), _array(received_ns)
    n, none = len(stamps), np.zeros(0, dtype=np.int64)
    if n == len(steps) and np.array_equal(stamps, steps):   # every step once, in order
        return np.arange(n), none, none
    in_run = in_steps(steps, stamps)
    if (n < 2 or bool(np.all(stamps[1:] > stamps[:-1]))) and in_run.all():
        return np.arange(n), none, none
    inside = np.flatnonzero(in_run)
    s, log = stamps[inside], received_ns[inside]
    if own:
        owner = (s, log)
    ahead = log < _owner_reached(*owner, s, previous=own) if owner is not None else np.zeros(len(s), dtype=bool)
    order = np.lexsort((np.arange(len(s)), ahead, s))   # by stamp, then the owner's step reached, then file order
    first = np.r_[True, s[order][1:] != s[order][:-1]] if len(s) else np.zeros(0, dtype=bool)
    return inside[order[first]], np.sort(inside[order[~first]]), np.flatnonzero(~in_run)


def unanswered(steps: np.ndarray, stamps: dict) -> np.ndarray:
    """The steps no topic but the owner's has: the chain answered none of its topics for them.
    In free-run a node skips a step it cannot answer (ft_sensor_driver on an F/T dropout: no
    fresh sample within max_sample_age_s), so these are the chain's misses, not recording
    losses (a lost message lacks on one topic, not on all)."""
    answers = [_array(s) for topic, s in stamps.items() if topic != OWNER_TOPIC]
    if not answers:
        return steps[:0]
    return steps[~np.isin(steps, np.concatenate(answers))]


def steps_missing(steps: np.ndarray, stamps: dict, answered_ns: int | None = None) -> dict[str, int]:
    """{topic: how many of `steps` the topic's stamps lack}: the owner's topic against every
    step, the others against the steps the chain answered (not the unanswered ones; with
    answered_ns, a failed run's RunEnd.answered_ns, none after it)."""
    answered = steps[~np.isin(steps, unanswered(steps, stamps))]
    if answered_ns is not None:
        answered = answered[answered <= answered_ns]
    return {topic: int(np.count_nonzero(~np.isin(steps if topic == OWNER_TOPIC else answered, _array(s))))
            for topic, s in stamps.items()}


def cycles_skipped(steps: np.ndarray, period_ns: int) -> int:
    """Cycles of the period grid from the first step to the last that have no step: the
    wall-clock loop's deadline misses (round((last - first) / period_ns) + 1 - len(steps), at
    least 0; 0 without steps)."""
    if not len(steps):
        return 0
    return max(int(round((int(steps[-1]) - int(steps[0])) / period_ns)) + 1 - len(steps), 0)


def unreceived(published: int, at_ns: int, stamps: Iterable[int]) -> int:
    """Messages the owner says it published (a `published` counter in its /diagnostics,
    stamped at_ns on the clock of the stamps) that did not arrive: published minus the stamps
    at or before at_ns, at least 0. A message published while the counter was read arrives
    uncounted, so this can miss one loss, never invent one."""
    return max(int(published) - int(np.count_nonzero(_array(stamps) <= at_ns)), 0)


def _recorded_steps(stamps: dict, nodes: dict | None, period_ns: int, steps: int | None) -> tuple[bool, np.ndarray]:
    """Whether a recorder's run is on the wall clock, and its steps (steps_of_run: on sim time
    up to step `steps` - 1, None: no end)."""
    wall = wall_clock_stamps(nodes, stamps.get(OWNER_TOPIC, ()), period_ns)
    return wall, steps_of_run(stamps, wall, period_ns, None if wall or not steps else (steps - 1) * period_ns)


def _recorded_end(stamps: dict, wall: bool, period_ns: int, steps: int | None, stop_ns: int | None,
                  run_end_ns: int) -> RunEnd:
    """failed_end of a recorder's failed run (on sim time up to step `steps` - 1 at most)."""
    return failed_end(stamps, wall, period_ns, run_end_ns, stop_ns if wall else (steps - 1) * period_ns if steps
                      else None)


def recorded_steps_missing(stamps: dict, nodes: dict | None, period_ns: int, steps: int | None,
                           stop_ns: int | None, published: tuple[int, int] | None = None,
                           run_end_ns: int | None = None) -> tuple[dict, str]:
    """What the recorder writes as avic_run_end steps_missing and steps_of_run, from the stamps
    it received on each stamped topic ({topic: stamps}) at the end of the run.

    On sim time: per topic, the run's `steps` (Scenario.steps; None: no end, and None per topic)
    minus the steps of the run received (a stray stamp is none: recorded_stray); steps_of_run
    "". On the wall clock (wall_clock_stamps): per topic, the steps of the run (run_steps up to
    stop_ns) it lacks, /joint_states also at least the owner's unreceived messages (published:
    servo_bridge's last (`published` counter, stamp) in /diagnostics, if any); steps_of_run
    PUBLISHED.
    A failed run (run_end_ns: the stamp of the owner's /run_end; of a stopped run, the last step
    every topic has) counts up to its end only
    (failed_end): on sim time per topic the grid steps up to RunEnd.last_ns (the owner's topics,
    SIM_OWNER_TOPICS) or RunEnd.answered_ns (the answer topics; none without an answer) minus
    those received; on the wall clock the steps up to the end, the answer topics' up to
    RunEnd.answered_ns, and `published` only if stamped at or before the end."""
    wall = wall_clock_stamps(nodes, stamps.get(OWNER_TOPIC, ()), period_ns)
    if run_end_ns is not None:
        end = _recorded_end(stamps, wall, period_ns, steps, stop_ns, run_end_ns)
        if wall:
            missing = steps_missing(end.steps, stamps, end.answered_ns)
            if published is not None and published[1] > run_end_ns:
                published = None
        else:
            missing = {}
            for topic, s in stamps.items():
                upto = end.last_ns if topic in SIM_OWNER_TOPICS else end.answered_ns
                s = _unique(s)
                missing[topic] = 0 if upto is None else \
                    upto // period_ns + 1 - int(np.count_nonzero(in_steps(end.steps, s) & (s <= upto)))
            return missing, ""
    elif not wall:
        every = _recorded_steps(stamps, nodes, period_ns, steps)[1]
        return {t: (steps - int(np.count_nonzero(in_steps(every, _unique(s))))) if steps else None
                for t, s in stamps.items()}, ""
    else:
        missing = steps_missing(run_steps(stamps, stop_ns), stamps)
    if published is not None and "/joint_states" in missing:
        missing["/joint_states"] = max(missing["/joint_states"], unreceived(*published, stamps["/joint_states"]))
    return missing, PUBLISHED


RECORDED_STRAY = "stray messages recorded as they came, counted as no step (stamped for no step of the run)"
"""How the recorder names the stray stamps it received (stray_note's lead)."""


def recorded_stray(stamps: dict, nodes: dict | None, period_ns: int, steps: int | None,
                   run_end_ns: int | None = None) -> dict[str, np.ndarray]:
    """The recorder's stray stamps ({topic: sorted stamps received that are no step of the run},
    stray_stamps) at the end of the run, on the steps recorded_steps_missing counts against (a
    failed run's: its steps and its owner's after the end, known_steps)."""
    wall, every = _recorded_steps(stamps, nodes, period_ns, steps)
    if run_end_ns is not None:
        every = known_steps(_recorded_end(stamps, wall, period_ns, steps, None, run_end_ns))
    return stray_stamps({t: _unique(s) for t, s in stamps.items()}, every)
