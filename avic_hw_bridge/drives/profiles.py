"""The drive profiles, by the name servo_bridge's `profile` parameter gives (pure, no ROS).

A new drive is one module implementing drives.base.DriveBus and one entry in DRIVES.
"""
from __future__ import annotations

from avic_hw_bridge.drives.base import DriveBus
from avic_hw_bridge.drives.epos4 import Epos4Bus
from avic_hw_bridge.drives.myrio import MyRioBus

DRIVES: dict[str, type[DriveBus]] = {bus.profile: bus for bus in (Epos4Bus, MyRioBus)}


def drive_bus_class(profile: str) -> type[DriveBus]:
    """The DriveBus of `profile`; ValueError naming the known ones otherwise."""
    if profile not in DRIVES:
        raise ValueError(f"unknown drive profile {profile!r}: {' or '.join(DRIVES)}")
    return DRIVES[profile]
