"""Armature-controlled DC motor with a gearhead, one per joint (sec. 4: Maxon DC-X 35 L, 60:1).

Electrical model per joint, qd the joint speed (rad/s):

    L di/dt = V - R i - k_b N qd,    k_b = 1 / k_n (V s/rad),    tau_joint = N eta k_t i.

The paper names the motor and the ratio but gives no parameter. The defaults are catalogue
nominal values of the maxon DCX 35 L GB KL 24 V winding, to be checked against the datasheet
of the actual motor: R = 0.317 ohm, L = 0.127 mH, k_t = 34.0 mN m/A, k_n = 281 rpm/V, rotor
inertia 79.6 g cm^2; 60:1 is the paper's; eta = 0.70 is an assumption for a three-stage
planetary gearhead; the supply limits V to +-24 V.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

RPM_PER_RAD_S = 30.0 / math.pi


@dataclass(frozen=True)
class DcMotor:
    """Motor + gearhead parameters (SI, except the catalogue's speed constant in rpm/V)."""

    resistance_ohm: float = 0.317
    inductance_h: float = 0.127e-3
    torque_constant_nm_a: float = 34.0e-3
    speed_constant_rpm_v: float = 281.0
    rotor_inertia_kg_m2: float = 79.6e-7
    gear_ratio: float = 60.0
    gear_efficiency: float = 0.70
    voltage_limit_v: float = 24.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"motor {f.name} must be finite and > 0, got {value}")
        if self.gear_efficiency > 1:
            raise ValueError(f"gear_efficiency must be <= 1, got {self.gear_efficiency}")
        # k_t [mN m/A] * k_n [rpm/V] = 30000/pi when both describe the same winding.
        product = self.torque_constant_nm_a * 1e3 * self.speed_constant_rpm_v
        if abs(product / (30000.0 / math.pi) - 1.0) > 0.01:
            raise ValueError(f"torque constant and speed constant disagree: k_t k_n = {product:.0f}"
                             f" mN m rpm/(A V), expected 30000/pi = {30000 / math.pi:.0f} within 1 %")

    @classmethod
    def from_config(cls, cfg: dict) -> "DcMotor":
        """From the `motor:` section of robot.yaml; keys are the field names, all optional."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - names)
        if unknown:
            raise ValueError(f"unknown motor parameter(s) {unknown}; known: {sorted(names)}")
        values = {}
        for key, value in cfg.items():
            if isinstance(value, (list, tuple, dict)):
                raise ValueError(f"motor {key} must be a scalar (one motor type for all joints)")
            values[key] = float(value)
        return cls(**values)

    @property
    def back_emf_constant(self) -> float:
        """k_b = 1/k_n in V s/rad (motor side)."""
        return RPM_PER_RAD_S / self.speed_constant_rpm_v

    @property
    def electrical_time_constant(self) -> float:
        """L / R (s), about 0.4 ms."""
        return self.inductance_h / self.resistance_ohm

    @property
    def torque_per_ampere(self) -> float:
        """Joint-side torque per armature ampere, N eta k_t (N m/A)."""
        return self.gear_ratio * self.gear_efficiency * self.torque_constant_nm_a

    @property
    def reflected_inertia(self) -> float:
        """Rotor inertia seen at the joint, J_rotor N^2 (kg m^2); the gearhead's own is neglected."""
        return self.rotor_inertia_kg_m2 * self.gear_ratio**2

    def current_step(self, i, voltage, qd, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(current at t + dt, mean current over the step), A, with V and qd (joint, rad/s) held.

        With i_ss = (V - k_b N qd) / R the ODE gives i(dt) = i_ss + (i0 - i_ss) exp(-dt R/L)
        and the mean i_ss + (i0 - i_ss) (1 - exp(-dt R/L)) L/(R dt). Exact for any dt, so
        L/R ~ 0.4 ms need not be resolved by the physics step; linear in (i, V, qd).
        """
        a = dt / self.electrical_time_constant
        decay, mean = math.exp(-a), -math.expm1(-a) / a
        emf = self.back_emf_constant * self.gear_ratio * np.asarray(qd, dtype=float)
        i_ss = (np.asarray(voltage, dtype=float) - emf) / self.resistance_ohm
        delta = np.asarray(i, dtype=float) - i_ss
        return i_ss + decay * delta, i_ss + mean * delta
