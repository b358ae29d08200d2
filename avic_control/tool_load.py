"""The weight of the tool mounted after the wrist F/T sensor, as the sensor measures it.

A wrist sensor carries the tool beyond it, so every raw sample holds the tool's weight besides
the contact force. In the vertical plane (robot.gravity_m_s2) that weight is fixed in
`base_link` but turns in `ft_sensor` as the last link turns (tool angle phi), so a tare taken
in the sensor frame cancels it at the tare pose only. The simulated sensor adds this wrench and
the F/T chain removes it (gravity compensation, as FZI's cartesian_controllers and the
ros2_controllers admittance controller do from the tool's mass and centre of mass): one
definition for both sides.

Wrench on the tool about the sensor origin, in `ft_sensor`, for mass m at centre of mass c:
F = R(phi)^T m g, T_z = c_x F_y - c_y F_x (the plane holds F, c and g, so Fz = Tx = Ty = 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from avic_control.jit import kernel

NO_TOOL = (0.0, 0.0, 0.0, 0.0, 0.0)
"""tool_weight's parameters (m, c_x, c_y, g_x, g_y) where a piece has no tool: a massless one. A
compiled caller passes them with has_tool False, so the tuple has the type of a real tool's."""


@dataclass(frozen=True)
class ToolLoad:
    """mass_kg (>= 0), com_m (x, y) in ft_sensor (m), gravity_m_s2 (x, y) in base_link."""

    mass_kg: float
    com_m: tuple[float, float]
    gravity_m_s2: tuple[float, float]

    def __post_init__(self):
        values = (self.mass_kg, *self.com_m, *self.gravity_m_s2)
        if len(self.com_m) != 2 or len(self.gravity_m_s2) != 2 or not all(map(math.isfinite, values)):
            raise ValueError(f"a tool load needs a finite mass, a 2-D com_m and a 2-D gravity, got {self}")
        if self.mass_kg < 0:
            raise ValueError(f"tool mass must be >= 0 kg, got {self.mass_kg}")

    @cached_property
    def parameters(self) -> tuple[float, float, float, float, float]:
        """(m, c_x, c_y, g_x, g_y): tool_weight's arguments."""
        return (float(self.mass_kg), float(self.com_m[0]), float(self.com_m[1]),
                float(self.gravity_m_s2[0]), float(self.gravity_m_s2[1]))

    def wrench(self, tool_angle: float) -> list[float]:
        """[Fx, Fy, Fz, Tx, Ty, Tz] (N, N m) of the tool's weight in ft_sensor at tool angle phi."""
        return list(tool_weight(self.parameters, float(tool_angle)))


@kernel
def tool_weight(tool: tuple[float, float, float, float, float], tool_angle: float) -> tuple[float, ...]:
    """The module's wrench for tool = (m, c_x, c_y, g_x, g_y) at tool angle phi, a 6-tuple:
    F = R(phi)^T m g, T_z = c_x F_y - c_y F_x."""
    mass, com_x, com_y, g_x, g_y = tool
    c, s = math.cos(tool_angle), math.sin(tool_angle)
    wx, wy = mass * g_x, mass * g_y
    fx, fy = c * wx + s * wy, -s * wx + c * wy          # R(phi)^T m g
    return fx, fy, 0.0, 0.0, 0.0, com_x * fy - com_y * fx


def weight_at(tool: ToolLoad | None, tool_angle: float) -> tuple[float, ...]:
    """ToolLoad.wrench(phi) as a 6-tuple (what the sensor's and the F/T chain's kernels take);
    zeros without a tool."""
    return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0) if tool is None else tool_weight(tool.parameters, float(tool_angle))
