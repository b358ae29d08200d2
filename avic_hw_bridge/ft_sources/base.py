"""The F/T source interface: where ft_sensor_driver's raw wrench of each control step comes from
(pure, no ROS).

What drives.base.DriveBus is to the drives, `FtSource` is to the F/T sensor: the one narrow
interface the ft_sensor_driver node uses, whatever the backend behind it. Each backend is one
module implementing it (`ft_sources.sim.SimSource`, plant_sim's /ft_sensor/raw;
`ft_sources.netft.NetFtSource`, an ATI Net F/T over UDP), named in
`ft_sources.backends.FT_SOURCES`: a third backend is one new module and one entry there.

The node pairs each step's raw wrench with the /joint_states of the same stamp (the sensor
frame turns with the last link) and processes it (avic_control.ft_processing); the source
says which raw wrench a step gets. The calls:
  open(params)          once, from the node's parameters (a live dict: runtime changes show)
  put(ns, raw)          a raw sample from `raw_topic`, whose joint state has not come yet
  sample(ns)            at the joint state stamped ns: the step's raw wrench, or None
  pop_events()          after each sample() and reset(): state changes for /diagnostics
  fault()               sources that latch faults (`latches_faults`): the latched cause, after
                        each sample() and drain() (the node tells the run's owner: /run_fault)
  status(), reset()     sources that latch faults: every second, ~/reset
  close()               when the node ends
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np


class FtSource(ABC):
    """The raw wrench (sensor frame: N, N m) of each control step (see the module docstring)."""

    backend: ClassVar[str]
    """The name ft_sensor_driver's `backend` parameter selects this source by (ft_sources.backends)."""

    raw_topic: ClassVar[str | None] = None
    """The topic of stamped raw samples the node subscribes to and put()s here; None: the source
    streams on its own and steps on /joint_states (the node then answers a resent joint state)."""

    latches_faults: ClassVar[bool] = False
    """The source latches faults: the node offers ~/reset (reset()) and reports status() every second."""

    @classmethod
    @abstractmethod
    def open(cls, params: Mapping[str, Any]) -> FtSource:
        """The source, started, from the node's parameters (the live dict of AvicNode.params)."""

    @abstractmethod
    def sample(self, ns: int) -> np.ndarray | None:
        """The raw wrench of the step stamped ns (its joint state has come), or None: none for it."""

    def put(self, ns: int, raw: np.ndarray) -> None:
        """A raw sample stamped ns from raw_topic whose joint state has not come yet."""
        raise TypeError(f"the {self.backend} F/T source reads no raw topic")

    def drain(self) -> None:
        """While no step comes (the node's idle timer, for a source with no raw_topic): take in
        what the source streamed, so that the next step finds only fresh data to read. Default:
        nothing to take."""

    def pop_events(self) -> list[tuple[str, str, dict]]:
        """(level, message, values) of each state change since the last call."""
        return []

    def fault(self) -> str | None:
        """The cause of the fault latched now (latches_faults), None while there is none."""
        return None

    def status(self) -> tuple[str, str, dict]:
        """(level, message, values): the source's state, for the node's report every second."""
        return "ok", f"{self.backend} ok", {}

    def reset(self) -> tuple[bool, str]:
        """~/reset: clear a latched fault if the cause is gone; (done, why)."""
        return False, "nothing to reset"

    def close(self) -> None:
        """Stop streaming and release what open() took."""
