"""The lockstep protocol's bookkeeping, shared by the nodes (docs/topics.md); no ROS import.

`classify` is every node's guard on an incoming stamp: a node answers each step once, so a
message stamped for the step it answered last is a resend (answered again from the cache),
and one stamped earlier, or ahead of the node's clock (/clock in lockstep), is dropped. A
message that cannot be a step of the run (e.g. one step ahead, from another publisher) thus
never takes the place of the step the plant waits for.

`StepAnswers` keeps the newest stamp seen on each topic of the chain that answers a step, so
the owner of the steps (plant_sim, servo_bridge) can name the node that went silent when a
step stays unanswered after `max_resends` resends (StepUnanswered: the run fails), or, in
free-run, when servo_bridge's command watchdog fires (quiet_after).

`Resends` is when the owner of a step (plant_sim, servo_bridge's BridgeLoop, the replayer)
sends it again and when it gives up: one policy, whether the owner waits on a timer or a
condition.
"""
from __future__ import annotations

import time
from typing import Callable

NEW, REPEAT, STALE, AHEAD = "new", "repeat", "stale", "ahead"

CHAIN = (("/wrench", "ft_sensor_driver"), ("/commanded_pose", "impedance_controller"),
         ("/joint_command", "ik_resolver"))
"""The topics that answer step k, in order, each with the node that publishes it."""


def classify(ns: int, answered_ns: int, clock_ns: int | None) -> str:
    """REPEAT if ns is the step answered last, STALE if earlier, AHEAD if later than clock_ns
    (None: no clock to compare with), else NEW."""
    if ns == answered_ns:
        return REPEAT
    if ns < answered_ns:
        return STALE
    if clock_ns is not None and ns > clock_ns:
        return AHEAD
    return NEW


def drop_reason(topic: str, ns: int, verdict: str, answered_ns: int, clock_ns: int | None) -> str:
    """One line for a dropped message (verdict STALE or AHEAD)."""
    if verdict == AHEAD:
        return (f"dropped {topic} stamped {ns / 1e9:.6f} s: ahead of this node's clock "
                f"({(clock_ns or 0) / 1e9:.6f} s; with use_sim_time the clock is /clock)")
    return f"dropped {topic} stamped {ns / 1e9:.6f} s: the step of {answered_ns / 1e9:.6f} s is answered already"


class StepAnswers:
    """The newest stamp seen on each CHAIN topic."""

    def __init__(self) -> None:
        self.newest = {topic: -1 for topic, _ in CHAIN}

    def saw(self, topic: str, ns: int) -> None:
        if ns > self.newest[topic]:
            self.newest[topic] = ns

    def silent(self, ns: int) -> str:
        """The first answer to the step stamped ns that never came, and whose it is."""
        i = next((i for i, (t, _) in enumerate(CHAIN) if self.newest[t] < ns), len(CHAIN) - 1)
        topic, node = CHAIN[i]
        newest = self.newest[topic]
        seen = f"newest {newest / 1e9:.6f} s" if newest >= 0 else "none yet"
        after = f" after the {CHAIN[i - 1][0]}" if i else ""
        return f"no {topic} stamped {ns / 1e9:.6f} s{after} ({seen}): {node} went silent"

    def quiet_after(self, ns: int, origin_ns: int = 0) -> str:
        """Why no command came after the one for the step stamped ns: the first CHAIN topic with
        nothing stamped later, and whose it is (stamps counted from origin_ns, the run's first:
        the wall clock in free-run); '' while no topic was seen, with nothing to tell it by."""
        if all(newest < 0 for newest in self.newest.values()):
            return ""
        topic, node = next(((t, n) for t, n in CHAIN if self.newest[t] <= ns), CHAIN[-1])
        return f"nothing on {topic} after {(ns - origin_ns) / 1e9:.6f} s: {node} went silent"


class StepUnanswered(RuntimeError):
    """A lockstep step still unanswered after max_resends resends: the run fails."""


class Resends:
    """The resends of the step being waited on: one due `timeout_s` of wall time after the
    last send; none counted while the run is held at step 0 (waiting for the recorder), and
    StepUnanswered(why(count)) when one more is due after `limit` of them."""

    def __init__(self, timeout_s: float, limit: int):
        self.timeout_s = timeout_s
        self.limit = limit
        self.count = 0          # of the step being waited on
        self.total = 0          # of the run, held ones included
        self.sent_at = time.monotonic()

    def sent(self) -> None:
        """A new step went out: its wait starts."""
        self.sent_at = time.monotonic()
        self.count = 0

    def left_s(self) -> float:
        """Wall time until the next resend is due (<= 0: due)."""
        return self.sent_at + self.timeout_s - time.monotonic()

    def take(self, why: Callable[[int], str], held: bool = False) -> None:
        """Count the resend the caller sends now, or raise StepUnanswered if the limit is spent."""
        if not held and self.count >= self.limit:
            raise StepUnanswered(why(self.count))
        self.count += not held
        self.total += 1
        self.sent_at = time.monotonic()


def unanswered(k: int, ns: int, resends: int, resend_timeout_s: float, answers: StepAnswers) -> str:
    """The one-line reason of a StepUnanswered."""
    return (f"step {k} ({ns / 1e9:.6f} s) unanswered after {resends} resends ({resends * resend_timeout_s:g} s): "
            f"{answers.silent(ns)}")
