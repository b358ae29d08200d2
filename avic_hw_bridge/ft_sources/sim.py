"""F/T source `sim`: the raw samples plant_sim publishes on /ft_sensor/raw (frame ft_sensor),
each kept until the /joint_states of its stamp has come (pure, no ROS)."""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import numpy as np

from avic_hw_bridge.ft_sources.base import FtSource

PENDING = 64
"""Raw samples kept while they wait for the joint state of their stamp (the oldest go first)."""


class SimSource(FtSource):
    backend = "sim"
    raw_topic = "/ft_sensor/raw"

    def __init__(self):
        self.raws: OrderedDict[int, np.ndarray] = OrderedDict()   # ns -> raw sample waiting for its joint state

    @classmethod
    def open(cls, params: Mapping[str, Any]) -> SimSource:
        return cls()

    def put(self, ns: int, raw: np.ndarray) -> None:
        self.raws[ns] = raw
        while len(self.raws) > PENDING:
            self.raws.popitem(last=False)

    def sample(self, ns: int) -> np.ndarray | None:
        """The raw sample stamped ns if it came first, else None (it is processed when it comes)."""
        return self.raws.pop(ns, None)
