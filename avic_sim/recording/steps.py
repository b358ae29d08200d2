"""The steps of a recorded run and which of them each topic lacks: one definition for the
recorder (its avic_run_end steps_missing) and the analysis (series.recording_status).

Every message of a step is stamped with the step's time (avic_control.topics), on one of two
time bases:
- sim time: step k is stamped k x period_ns from 0 (plant_sim, lockstep or free-run;
  servo_bridge with timing lockstep; the batch). The run's steps are 0..n-1 (Scenario.steps),
  whether or not they arrived, and a step missing from the file is a recording loss.
- the wall clock (servo_bridge with timing free-run): each step is stamped with the wall clock
  (ns since the epoch) at its SYNC, and a cycle the loop did not make (a deadline miss) has no
  step at all. The steps of the run are then the stamps the owner published, as far as the
  recording shows them (run_steps): the union of the stamps on /joint_states and on the chain's
  topics (each answers a /joint_states stamp, so a /joint_states message the recorder lost
  still shows), counted from the first (the origin every node counts from, AvicNode.run_ns).
  The cycles of the period grid without a step (cycles_skipped) are the loop's deadline misses,
  not losses of the recording; so are the steps the chain answered on none of its topics
  (unanswered: a node skipped them, e.g. ft_sensor_driver on an F/T dropout). A loss of the
  recording is a step one topic lacks where another answer topic has it (steps_missing).
"""
from __future__ import annotations

from typing import Iterable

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


def wall_clock_stamps(nodes: dict | None, stamps: Iterable[int] = (), period_ns: int | None = None) -> bool:
    """Whether a run's steps are stamped on the wall clock: servo_bridge's `timing` parameter
    is free-run (in `nodes`, {node: {parameter: value}}, as avic_run_end holds them); plant_sim
    and the batch always stamp sim time. Without the owner's parameters (a file that was never
    closed, an owner that did not answer the recorder's request), whether any of `stamps` is
    off the k x period_ns grid."""
    nodes = nodes or {}
    bridge = nodes.get("servo_bridge") or {}
    if "timing" in bridge:
        return bridge["timing"] == "free-run"
    if any(name in nodes for name in SIM_TIME_OWNERS) or not period_ns:
        return False
    return bool(np.any(_array(stamps) % period_ns))


def run_steps(stamps: dict, stop_ns: int | None) -> np.ndarray:
    """The steps (sorted ns stamps) of a wall-clock run from the stamps of its stamped topics
    ({topic: stamps}): their union, from the first up to and including the first step at or
    after stop_ns from it, the step on which the owner ended the run (later ones are the
    nodes' linger after their end, LINGER_S); None: every step."""
    parts = [_array(s) for s in stamps.values()]
    steps = np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
    if stop_ns is not None and len(steps):
        steps = steps[:np.searchsorted(steps, steps[0] + stop_ns, side="left") + 1]
    return steps


OWNER_TOPIC = "/joint_states"
"""The owner's topic: every other stamped topic answers one of its steps."""


def unanswered(steps: np.ndarray, stamps: dict) -> np.ndarray:
    """The steps no topic but the owner's has: the chain answered none of its topics for them.
    In free-run a node skips a step it cannot answer (ft_sensor_driver on an F/T dropout: no
    fresh sample within max_sample_age_s), so these are the chain's misses, not recording
    losses (a lost message lacks on one topic, not on all)."""
    answers = [_array(s) for topic, s in stamps.items() if topic != OWNER_TOPIC]
    if not answers:
        return steps[:0]
    return steps[~np.isin(steps, np.concatenate(answers))]


def steps_missing(steps: np.ndarray, stamps: dict) -> dict[str, int]:
    """{topic: how many of `steps` the topic's stamps lack}: the owner's topic against every
    step, the others against the steps the chain answered (not the unanswered ones)."""
    answered = steps[~np.isin(steps, unanswered(steps, stamps))]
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


def recorded_steps_missing(stamps: dict, nodes: dict | None, period_ns: int, steps: int | None,
                           stop_ns: int | None, published: tuple[int, int] | None = None) -> tuple[dict, str]:
    """What the recorder writes as avic_run_end steps_missing and steps_of_run, from the stamps
    it received on each stamped topic ({topic: stamps}) at the end of the run.

    On sim time: per topic, the run's `steps` (Scenario.steps; None: no end, and None per topic)
    minus the stamps received; steps_of_run "". On the wall clock (wall_clock_stamps): per
    topic, the steps of the run (run_steps up to stop_ns) it lacks, /joint_states also at
    least the owner's unreceived messages (published: servo_bridge's last (`published`
    counter, stamp) in /diagnostics, if any); steps_of_run PUBLISHED."""
    if not wall_clock_stamps(nodes, stamps.get("/joint_states", ()), period_ns):
        return {t: (steps - len(s)) if steps else None for t, s in stamps.items()}, ""
    missing = steps_missing(run_steps(stamps, stop_ns), stamps)
    if published is not None and "/joint_states" in missing:
        missing["/joint_states"] = max(missing["/joint_states"], unreceived(*published, stamps["/joint_states"]))
    return missing, PUBLISHED
