"""Joint-side SI units <-> drive units, through the encoder and the gear (pure, no ROS).

A joint angle q (rad, at the gearhead output) is seen by the drive as encoder increments at
the motor shaft:

    inc = direction * (q - offset_rad) * gear_ratio * counts_per_rev / (2 pi)

with `counts_per_rev` the increments per motor revolution after quadrature decoding (a
1024-line encoder gives 4 x 1024 = 4096) and `gear_ratio` the motor turns per joint turn
(60 for the paper's 60:1 gearheads). Velocities go to the unit the drive object needs:
motor rpm (EPOS4's default velocity unit for 0x606C / 0x60FF) or increments per second.
Torques: CiA 402 0x6077 "torque actual value" is per mille of the motor rated torque
(0x6076, mN m); the joint torque is that times the gear ratio and the gear efficiency.

Conversions are exact inverses up to the rounding to whole increments: with 4096 x 60
increments per joint turn the resolution is 2 pi / 245760 = 2.6e-5 rad.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from avic_control.plant.motor import DcMotor

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1
VELOCITY_UNITS = ("rpm", "inc/s")


def _int(value: float, lo: int, hi: int, what: str) -> int:
    if not math.isfinite(value):
        raise ValueError(f"{what}: {value} is not finite")
    n = round(value)
    if not lo <= n <= hi:
        raise ValueError(f"{what}: {n} outside [{lo}, {hi}]")
    return n


@dataclass(frozen=True)
class JointScaling:
    """Unit conversion of one joint (see the module docstring for the formulas)."""

    counts_per_rev: int = 4096
    gear_ratio: float = DcMotor.gear_ratio
    direction: int = 1
    offset_rad: float = 0.0
    velocity_unit: str = "rpm"
    rated_torque_mNm: float = 93.4      # motor rated torque (0x6076); DCX 35 L nominal, check the datasheet
    gear_efficiency: float = DcMotor.gear_efficiency

    def __post_init__(self) -> None:
        if int(self.counts_per_rev) != self.counts_per_rev or self.counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev must be a positive integer, got {self.counts_per_rev}")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ValueError(f"gear_ratio must be > 0, got {self.gear_ratio}")
        if self.direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {self.direction}")
        if self.velocity_unit not in VELOCITY_UNITS:
            raise ValueError(f"velocity_unit must be one of {VELOCITY_UNITS}, got {self.velocity_unit!r}")
        if not self.rated_torque_mNm > 0 or not 0 < self.gear_efficiency <= 1:
            raise ValueError("need rated_torque_mNm > 0 and 0 < gear_efficiency <= 1")

    @functools.cached_property
    def inc_per_rad(self) -> float:
        """Encoder increments per joint radian (signed by `direction`); computed once (a drive's
        and its emulator's every frame convert with it)."""
        return self.direction * self.gear_ratio * self.counts_per_rev / (2.0 * math.pi)

    # position -------------------------------------------------------------------------
    def rad_to_inc(self, q: float) -> int:
        return _int((q - self.offset_rad) * self.inc_per_rad, INT32_MIN, INT32_MAX, "position")

    def inc_to_rad(self, inc: int) -> float:
        return inc / self.inc_per_rad + self.offset_rad

    # velocity -------------------------------------------------------------------------
    def rad_s_to_rpm(self, qd: float) -> float:
        """Joint rad/s -> motor rpm (not rounded)."""
        return qd * self.direction * self.gear_ratio * 60.0 / (2.0 * math.pi)

    def rpm_to_rad_s(self, rpm: float) -> float:
        return rpm * 2.0 * math.pi / (60.0 * self.gear_ratio * self.direction)

    def rad_s_to_inc_s(self, qd: float) -> float:
        return qd * self.inc_per_rad

    def inc_s_to_rad_s(self, v: float) -> float:
        return v / self.inc_per_rad

    def velocity_to_raw(self, qd: float) -> int:
        """Joint rad/s -> the int32 drive velocity in `velocity_unit`."""
        v = self.rad_s_to_rpm(qd) if self.velocity_unit == "rpm" else self.rad_s_to_inc_s(qd)
        return _int(v, INT32_MIN, INT32_MAX, "velocity")

    def raw_to_velocity(self, raw: int) -> float:
        return self.rpm_to_rad_s(raw) if self.velocity_unit == "rpm" else self.inc_s_to_rad_s(raw)

    # torque ---------------------------------------------------------------------------
    def nm_to_permille(self, tau: float) -> int:
        """Joint torque (N m) -> 0x6077 torque actual (per mille of the rated motor torque)."""
        motor = tau / (self.gear_ratio * self.gear_efficiency) * self.direction
        return _int(1000.0 * motor / (self.rated_torque_mNm * 1e-3), INT16_MIN, INT16_MAX, "torque")

    def permille_to_nm(self, permille: int) -> float:
        motor = permille / 1000.0 * self.rated_torque_mNm * 1e-3
        return motor * self.gear_ratio * self.gear_efficiency * self.direction


@dataclass(frozen=True)
class JointLimits:
    """Position range (rad) and speed limit (rad/s, > 0) of one joint."""

    q_min: float
    q_max: float
    qd_max: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.q_min) and math.isfinite(self.q_max) and self.q_min < self.q_max):
            raise ValueError(f"need finite q_min < q_max, got [{self.q_min}, {self.q_max}]")
        if not (math.isfinite(self.qd_max) and self.qd_max > 0):
            raise ValueError(f"qd_max must be > 0, got {self.qd_max}")

    def clamp(self, q: float) -> float:
        return min(max(q, self.q_min), self.q_max)

    def inc_range(self, scaling: JointScaling) -> tuple[int, int]:
        """The position range in increments (ordered), e.g. for 0x607D software limits."""
        a, b = scaling.rad_to_inc(self.q_min), scaling.rad_to_inc(self.q_max)
        return min(a, b), max(a, b)
