"""The /markers of a run, from the graph's own messages: what the live view serves to Foxglove and
the recorder writes into the MCAP, one implementation (no ROS import: the numbers it needs are read
from the messages' CDR by avic_ros.topics, and the nodes turn the primitives into a MarkerArray's
CDR with avic_ros.messages.marker_array_cdr).

`StepMarkers` is offered every /joint_states, /wrench and /commanded_pose message as it comes; for
each /commanded_pose that its `Decimator` lets through it gives the scene (avic_control.scene) of
that step, the arm at the step's joint angles, x_c and the step's force, once the three are in.

Decimation: time is cut into slots of 1/rate; a message goes out if it is the first one of its
topic in its slot. In lockstep at 1 kHz and 100 Hz, that is each step stamped at a multiple of
10 ms, and a resent step (same stamp) never goes out twice. A stamp going back (a replay started
again) starts a new slot at once.
"""
from __future__ import annotations

from avic_control.scene import Scene
from avic_control.timebase import Decimator
from avic_ros.topics import joint_positions, stamp_ns, stamped_doubles

MARKER_TOPICS = ("/joint_states", "/wrench", "/commanded_pose")
"""What StepMarkers is offered: the step's joint angles, force and commanded point."""


class Recent:
    """The last `size` messages of a topic, by stamp: 2 s of a 1 kHz run, so that a step's message
    is still here when another topic, lagging behind it, brings the same step (CI: a loaded
    recorder took /commanded_pose more than 32 steps after /joint_states)."""

    def __init__(self, size: int = 2000):
        self.size = size
        self._by_ns: dict[int, bytes] = {}

    def put(self, ns: int, data: bytes) -> None:
        self._by_ns.pop(ns, None)
        self._by_ns[ns] = data
        if len(self._by_ns) > self.size:
            del self._by_ns[next(iter(self._by_ns))]

    def get(self, ns: int) -> bytes | None:
        return self._by_ns.get(ns)


class StepMarkers:
    """The scene of each decimated /commanded_pose step, once that step's /joint_states and /wrench
    are in too: the three come from different writers, in any order; it reads the joint angles, the
    force (x, y) and the commanded point (x, y) from their CDR. Each topic comes in order, so a
    step still waiting when a later one is complete lost one of its messages: it is dropped, as
    is the oldest of more than `pending` waiting."""

    def __init__(self, scene: Scene, rate_hz: float, pending: int = 100):
        self.scene = scene
        self.decimator = Decimator(rate_hz)
        self.pending = pending
        self.recent = {"/joint_states": Recent(), "/wrench": Recent()}
        self._poses: dict[int, bytes] = {}     # due /commanded_pose messages waiting for their step

    def offer(self, topic: str, data: bytes):
        """(stamp ns, primitives) when this message completes a due step, else None."""
        ns = stamp_ns(data)
        recent = self.recent.get(topic)
        if recent is not None:
            recent.put(ns, data)
        elif topic == "/commanded_pose" and self.decimator.due(ns):
            self._poses[ns] = data
            if len(self._poses) > self.pending:
                del self._poses[min(self._poses)]
        else:
            return None
        for step in sorted(self._poses):
            joints, wrench = self.recent["/joint_states"].get(step), self.recent["/wrench"].get(step)
            if joints is not None and wrench is not None:
                pose = self._poses.pop(step)
                for older in [k for k in self._poses if k < step]:
                    del self._poses[older]
                return step, self.scene.primitives(joint_positions(joints), stamped_doubles(pose, 2),
                                                   stamped_doubles(wrench, 2))
        return None
