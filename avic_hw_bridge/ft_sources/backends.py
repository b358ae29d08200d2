"""The F/T sources, by the name ft_sensor_driver's `backend` parameter gives (pure, no ROS).

A new backend is one module implementing ft_sources.base.FtSource and one entry in FT_SOURCES.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from avic_hw_bridge.ft_sources.base import FtSource
from avic_hw_bridge.ft_sources.netft import NetFtSource
from avic_hw_bridge.ft_sources.sim import SimSource

FT_SOURCES: dict[str, type[FtSource]] = {source.backend: source for source in (SimSource, NetFtSource)}


def open_ft_source(backend: str, params: Mapping[str, Any]) -> FtSource:
    """The source of `backend`, opened from the node's parameters; ValueError naming the known
    backends otherwise."""
    if backend not in FT_SOURCES:
        raise ValueError(f"unknown F/T backend {backend!r}: {' or '.join(FT_SOURCES)}")
    return FT_SOURCES[backend].open(params)
