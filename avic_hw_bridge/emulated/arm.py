"""The simulated arm behind the emulated drives: the plant coupling every drive emulator shares.

The drives move the same simulated robot the batch simulator and plant_sim use
(`avic_control.build.build_plant(scenario)`: arm dynamics, DC motors, 60:1 gears, the PID
servo, the environment), one control period per SYNC (EPOS4) or per complete set of
setpoints (myRIO). The contact wrench goes through the scenario's F/T sensor model
(`build_sensor`); the emulators hand it to an emulated Net F/T (emulated.netft.NetFtServer,
loopback only), so the hardware graph runs exactly its real code paths.

Time: the plant advances one control period per SYNC, whatever the wall time between two
SYNCs, so the emulation is as fast as the bridge drives it (lockstep) or real time (free-run).
A drive latches its targets with `latch` at a SYNC and the plant integrates the ramp to them
with `advance` at the next; a joint whose drive is not powered is held where it was (`freeze`:
the holding brake of a real axis, emulated by the servo holding that position).
"""
from __future__ import annotations

import numpy as np

from avic_control.build import build_plant, build_sensor
from avic_control.robot_model import tool_angle
from avic_hw_bridge.hardware import DriveConfig
from avic_hw_bridge.units import JointScaling


class EmulatedArm:
    """The scenario's plant + F/T sensor model, stepped one control period at a time."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.plant = build_plant(scenario)
        self.plant.warm_up()   # no multi-second stall at the first SYNC (numba compilation)
        self.sensor = build_sensor(scenario)
        self.n = self.plant.n
        self.period_s = scenario.period_s
        self.hold = self.plant.q.copy()           # reference of a joint that is not enabled
        self._ref0 = self.plant.q.copy()          # ramp start of the current interval
        self._ref1 = self.plant.q.copy()          # ramp end (latched target)
        self.steps = 0
        self.raw_wrench = self.measure()

    def latch(self, targets, enabled) -> None:
        """At a SYNC: the next interval ramps from the last target to `targets` (rad)."""
        for i in range(self.n):
            if enabled[i]:
                self._ref0[i] = self._ref1[i]
                self._ref1[i] = targets[i]
            else:
                self._ref0[i] = self._ref1[i] = self.hold[i]

    def advance(self) -> None:
        """Integrate the interval since the last SYNC with the latched ramp."""
        self.plant.step(self._ref0.copy(), (self._ref1 - self._ref0) / self.period_s)
        self.steps += 1
        self.raw_wrench = self.measure()

    def measure(self) -> np.ndarray:
        return self.sensor.measure(self.plant.tool_force, tool_angle(self.plant.q))

    def freeze(self, i: int) -> None:
        """Joint i leaves the powered state: hold it where it is."""
        self.hold[i] = self._ref0[i] = self._ref1[i] = float(self.plant.q[i])

    def demand(self, i: int) -> float:
        """The reference at the current instant (end of the last integrated ramp)."""
        return float(self._ref0[i])


def scalings_from_scenario(scenario, counts_per_rev: int = 4096, velocity_unit: str = "rpm") -> list[JointScaling]:
    """The drives' scalings as the bridge computes them (DriveConfig.from_scenario)."""
    return DriveConfig.from_scenario(scenario, counts_per_rev=counts_per_rev, velocity_unit=velocity_unit).scalings
