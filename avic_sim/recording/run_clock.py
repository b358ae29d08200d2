"""RunClock: the log time of each recorded message, on the run's own clock (pure, no ROS).

A message's log time is its header stamp (a stamped type: recording.schemas.is_stamped), an
unstamped one's (/impedance_controller/mode, /ik_resolver/manipulability, /markers) the newest
stamp recorded before it (0 before any): the simulated time of its step in a lockstep run, the
cycle's wall-clock time in a free-run one. So Foxglove, which places a plot's point at its
header stamp (or log time) less the file's first log time, and `avic replay` on log times show
each event at the time of its step, as a lockstep run at a fraction of real time would not on
the wall clock. The wall clock at which the recorder took the message is the record's
publish_time (in files written before this rule, both times were that wall clock; readers that
order by arrival take publish_time: recording.scan, replay).
"""
from __future__ import annotations

from avic_ros.topics import stamp_ns
from avic_sim.recording.schemas import is_stamped


class RunClock:
    """The log times of a run's messages, topic by topic (module doc)."""

    def __init__(self, types: dict[str, str]):
        """types: {topic: type name} of every topic that may be written."""
        self.stamped = {topic: is_stamped(type_name) for topic, type_name in types.items()}
        self.now_ns = 0     # the newest stamp so far

    def log_time(self, topic: str, data: bytes) -> int:
        """The log time of `data` (CDR) on topic: its stamp, or the newest stamp before it."""
        if self.stamped.get(topic) and len(data) >= 12:
            ns = stamp_ns(data)
            if ns > self.now_ns:
                self.now_ns = ns
            return ns
        return self.now_ns
