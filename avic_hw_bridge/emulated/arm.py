"""The simulated arm behind the emulated drives: the plant coupling every drive emulator shares.

The drives move the same simulated robot the batch simulator and plant_sim use
(`avic_control.build.build_plant(scenario)`: arm dynamics, DC motors, 60:1 gears, the PID
servo, the environment), one control period per SYNC (EPOS4) or per complete set of
setpoints (myRIO). The contact wrench goes through the scenario's F/T sensor model
(`build_sensor`); the emulators hand it to an emulated Net F/T (emulated.netft.NetFtServer,
loopback only), so the hardware graph runs exactly its real code paths.

Time: in lockstep the plant advances one control period per SYNC, whatever the wall time
between two SYNCs, so the emulation is as fast as the bridge drives it. In free-run
(`realtime`) it follows the SYNCs' arrival times as real drives follow the wall clock
(`catch_up`): a SYNC that comes whole periods late finds the plant held at the last target
for those periods, and one that comes a period early (the master's first, irregular ticks)
finds the plant already there and not integrated on, so the plant's time stays the master's
stamps' time when the master misses a cycle or bunches two. A SYNC is judged by its arrival
time, not by when the emulator took it, so the emulator's own delays hold no period it could
not give back. The plant's time 0 is the
first SYNC's arrival, as the master's is its first stamp; its periods are then moved onto the
grid the SYNCs keep (`GRID_SYNCS`: the master's first ticks are irregular, and its first may
come up to a period off the grid of the rest), with the plant's clock shifted by as much
(Plant.time_offset_s). A real drive samples when the SYNC comes; counted in whole periods from
the first SYNC alone, a first tick off the grid would shift every later sample by as much
(bench/RESULTS.md, "Emulated arm: the time of a SYNC").
At SYNC k a drive samples the plant (its TPDOs), then `latch`es its targets and `advance`
integrates the ramp to them over [t_k, t_k+1) at once: the plant then already holds the state
SYNC k+1 samples, and its integration is off the SYNC-to-feedback path, as a real
drive's sampling is. A joint whose drive is not powered is held where it was (`freeze`: the
holding brake of a real axis, emulated by the servo holding that position); a freeze between
two SYNCs takes effect at the next one (a synchronous RPDO's CiA 301 timing).
"""
from __future__ import annotations

import cmath
import statistics
import time
from collections import deque

import numpy as np

from avic_control.build import build_plant, build_sensor
from avic_control.robot_model import tool_angle
from avic_hw_bridge.hardware import DriveConfig
from avic_hw_bridge.units import JointScaling

GRID_SYNCS = (20, 120)
"""Free-run: the SYNCs (counted from the first, 0) whose arrival phases place the plant's periods
on the master's grid, at the last of them: after the first, irregular ticks."""


class EmulatedArm:
    """The scenario's plant + F/T sensor model, stepped one control period at a time."""

    def __init__(self, scenario, *, realtime: bool = False):
        self.scenario = scenario
        self.realtime = realtime
        self.plant = build_plant(scenario)
        self.plant.warm_up()   # no multi-second stall at the first SYNC (numba compilation)
        self.sensor = build_sensor(scenario)
        self.n = self.plant.n
        self.period_s = scenario.period_s
        self.hold = self.plant.q.copy()           # reference of a joint that is not enabled
        self._ref0 = self.plant.q.copy()          # ramp start of the current interval
        self._ref1 = self.plant.q.copy()          # ramp end (latched target)
        self.steps = 0
        self.held_periods = 0                     # free-run: periods held for late SYNCs (catch_up)
        self.early_syncs = 0                      # free-run: SYNCs a period early, not integrated on (catch_up)
        self._ahead = False                       # this SYNC came a period early: advance() integrates nothing
        self.late_syncs = 0                       # free-run: SYNCs taken a period or more after they came (late)
        self.work_s = deque(maxlen=100_000)       # the emulator's work per SYNC (s), for work_summary
        self._t_first = None                      # free-run: the first SYNC's arrival, the plant's time 0
        self._phases = []                         # free-run: arrival phases of GRID_SYNCS (periods)
        self._syncs = 0                           # free-run: SYNCs since the first
        self.raw_wrench = self.measure()

    def count_late(self, arrived: float) -> None:
        """Free-run: count in `late_syncs` a SYNC that came in (`arrived`, the wall clock,
        time.time()) a period or more before the emulator took it: the emulator fell behind (its
        CPU taken), where real drives answer within microseconds. Its answer is then late too,
        and a TPDO carries no cycle number: the master may take it for its next cycle's. Such a
        SYNC is answered all the same: unanswered, the master would get no feedback for as long
        as the emulator is behind (bench/RESULTS.md, "Emulated arm: the time of a SYNC")."""
        if self.realtime and time.time() - arrived >= self.period_s:
            self.late_syncs += 1

    def catch_up(self, arrived: float) -> None:
        """At a SYNC, before sampling (free-run only), by its arrival time (`arrived`, the bus's
        receive timestamp, s) since the first SYNC's, in whole periods: hold the last target for
        every period the plant is behind it; a plant a period or more ahead of it is not
        integrated on at this SYNC (`advance`)."""
        if not self.realtime:
            return
        if self._t_first is None:
            self._t_first = arrived
            return
        self._place_on_grid(arrived)
        on_grid = self._t_first + self.plant.time_offset_s    # a SYNC instant of the grid the plant steps on
        behind = round((arrived - on_grid) / self.period_s) - self.steps
        self._ahead = behind < 0
        self.early_syncs += self._ahead
        if behind > 0:
            hold = self._ref1.copy()
            for _ in range(behind):
                self.plant.step(hold)
            self.steps += behind
            self.held_periods += behind
            self._ref0[:] = hold
            self.raw_wrench = self.measure()

    def _place_on_grid(self, arrived: float) -> None:
        """Collect the phases of GRID_SYNCS' arrivals against the first's; at the last, move the
        plant's periods onto their grid (the median phase), its clock shifted by as much: the
        SYNCs then sample the plant at their own time since the first SYNC, to within the
        master's jitter, not at the nearest whole period (module docstring)."""
        first, last = GRID_SYNCS
        self._syncs += 1                          # this SYNC's number
        if not first <= self._syncs <= last:
            return
        phase = (arrived - self._t_first) / self.period_s
        phase -= round(phase)
        self._phases.append(phase)
        if self._syncs < last:
            return
        # the standard library, not numpy: np.median's first call imports numpy.ma (~15 ms, a
        # SYNC unanswered for as long; 21 of them latch the master's feedback fault)
        around = cmath.phase(sum(cmath.exp(2j * cmath.pi * p) for p in self._phases)) / (2 * cmath.pi)
        shift = around + statistics.median((p - around + 0.5) % 1.0 - 0.5 for p in self._phases)
        self.plant.time_offset_s = ((shift + 0.5) % 1.0 - 0.5) * self.period_s

    def latch(self, targets, enabled) -> None:
        """At a SYNC: the next interval ramps from the last target to `targets` (rad)."""
        for i in range(self.n):
            if enabled[i]:
                self._ref0[i] = self._ref1[i]
                self._ref1[i] = targets[i]
            else:
                self._ref0[i] = self._ref1[i] = self.hold[i]

    def advance(self) -> None:
        """Integrate the interval from this SYNC to the next with the latched ramp (nothing at a
        SYNC that came a period early: the plant is there already)."""
        if self._ahead:
            self._ahead = False
            return
        self.plant.step(self._ref0.copy(), (self._ref1 - self._ref0) / self.period_s)
        self.steps += 1
        self.raw_wrench = self.measure()

    def work_summary(self) -> str:
        """'work per SYNC p50 .. us, p99 .. us, max .. us' of the SYNCs in work_s."""
        if not self.work_s:
            return "no SYNC"
        us = np.asarray(self.work_s) * 1e6
        p50, p99 = np.percentile(us, [50, 99])
        return f"work per SYNC p50 {p50:.0f} us, p99 {p99:.0f} us, max {us.max():.0f} us"

    def measure(self) -> np.ndarray:
        return self.sensor.measure(self.plant.tool_force, tool_angle(self.plant.q))

    def freeze(self, i: int) -> None:
        """Joint i leaves the powered state: hold it where it is."""
        self.hold[i] = self._ref0[i] = self._ref1[i] = float(self.plant.q[i])

    def move_by_hand(self, q) -> None:
        """The arm moved by hand, with no drive powered, to `q` (rad): at rest there, held as a
        brake holds it, every joint's reference there (for `avic hw calibrate`'s tests)."""
        self.plant.reset(q, self.plant.step_index)
        self.hold[:] = self._ref0[:] = self._ref1[:] = self.plant.q
        self.raw_wrench = self.measure()

    def demand(self, i: int) -> float:
        """The reference at the plant's instant (the end of the last integrated ramp)."""
        return float(self._ref1[i])


def scalings_from_scenario(scenario, counts_per_rev: int = 4096, velocity_unit: str = "rpm") -> list[JointScaling]:
    """The drives' scalings as the bridge computes them (DriveConfig.from_scenario)."""
    return DriveConfig.from_scenario(scenario, counts_per_rev=counts_per_rev, velocity_unit=velocity_unit).scalings
