"""The drive-bus interface: N joint drives on one bus, as the bridge runs them (pure, no ROS).

What python-can's BusABC is to CAN interfaces, `DriveBus` is to drive profiles: the one
narrow interface `bridge.BridgeLoop` and `hardware.Hardware` use, whatever the protocol
behind it. Each profile is one module implementing it (`drives.epos4.Epos4Bus`, CiA 402
over canopen; `drives.myrio.MyRioBus`, docs/myrio_can_protocol.md), named in
`drives.profiles.DRIVES`: a third drive is one new module and one entry there.

The calls, in order:
  open(cfg, can_bus)            hardware.Hardware, from its DriveConfig and python-can bus
  configure()                   once, before the loop (blocking set-up of the drives)
  per cycle (BridgeLoop.cycle): pop_events(), bus_off(), [Bridge.step], send(...),
                                wait_feedback(timeout), feedback(now)
  diagnostics()                 with every bridge event and servo_bridge's status report
  close(), then shutdown()      Hardware.close: stop the drives, then release the bus
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import can


@dataclass
class DriveFeedback:
    """What one drive reported for one cycle, in joint SI units (bridge input)."""

    position: float
    velocity: float
    effort: float
    state: str                  # enabled, quick_stop, fault, disabled, unknown
    fresh: bool                 # updated for the current cycle
    alive: bool                 # heartbeat (or feedback stream) present
    detail: str = ""            # profile-specific: CiA 402 state name, flags, last EMCY


class DriveBus(ABC):
    """N drives on one bus, one exchange per control cycle (see the module docstring)."""

    profile: ClassVar[str]
    """The name servo_bridge's `profile` parameter selects this bus by (drives.profiles)."""

    @classmethod
    @abstractmethod
    def open(cls, cfg, can_bus: can.BusABC) -> DriveBus:
        """The bus of `cfg` (a hardware.DriveConfig: ids, scalings, limits, period and the
        profile's own fields) on the opened `can_bus`, not configured yet. It owns `can_bus`
        from here on: shutdown() releases it."""

    @abstractmethod
    def configure(self) -> None:
        """Set the drives up for cyclic operation (blocking); raises if that fails (EPOS4: a drive
        that does not answer its SDOs or sends no heartbeat)."""

    @abstractmethod
    def send(self, targets_rad, velocities_rad_s, actions) -> None:
        """One cycle: each drive's target (rad), velocity feed-forward (rad/s) and action
        ('run', 'enable', 'quick_stop', 'fault_reset', 'disable': bridge.ACTIONS). Starts the
        exchange whose answers wait_feedback waits for."""

    @abstractmethod
    def wait_feedback(self, timeout_s: float) -> bool:
        """True once every drive has answered this cycle's send; False (counted in
        diagnostics) after timeout_s."""

    @abstractmethod
    def feedback(self, now: float) -> list[DriveFeedback]:
        """Each drive's newest feedback; `now` (time.monotonic()) judges whether it is alive."""

    @abstractmethod
    def pop_events(self) -> list[tuple[str, str]]:
        """(level, text) of each drive report since the last call (EMCYs, fault flags and
        codes): level 'error' for a fault, 'ok' for a report that a fault is gone."""

    @abstractmethod
    def bus_off(self) -> bool:
        """True while the CAN interface reports bus off."""

    @abstractmethod
    def diagnostics(self) -> dict:
        """Counters for /diagnostics: rejected frames, error frames, late feedback, ..."""

    @abstractmethod
    def close(self) -> None:
        """Stop the drives (quick stop, then power off) and end the cyclic exchange."""

    @abstractmethod
    def shutdown(self) -> None:
        """Release the python-can bus given to open() (after close())."""


def can_bus_off(can_bus: can.BusABC) -> bool:
    """True when the interface reports bus off (python-can BusState.ERROR); False when it
    cannot tell."""
    try:
        return can_bus.state == can.BusState.ERROR
    except (AttributeError, NotImplementedError):
        return False
