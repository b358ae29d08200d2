"""The arm and its surface as drawing primitives, for a 3D view (Foxglove's 3D panel): plain
data, no ROS import (`avic_ros.messages.marker_array_cdr` turns them into a
visualization_msgs/MarkerArray; the live viewer and the recorder send and store those).

Everything lies in the x-y plane of `base_link` (z = 0), in m:

- `links`: a line strip through the base, every joint and the tool tip, i.e.
  `PlanarArm.link_points(q)`: the forward kinematics (eq. 1) of each partial chain;
- `joints`: a sphere at the base and at each joint (the tip excluded);
- `tool`: a cube at the tool tip, fk(q);
- `surface`: the profile along the scenario's path, its crack or burr drawn with vertical edges
  (`Surface.polyline`, the profile's one home); the same in every frame;
- `x_c`: a sphere at the commanded point (/commanded_pose), when there is one;
- `force`: an arrow from the tool tip along f_e = -f_tool (docs/conventions.md: /wrench carries
  the force on the tool, f_e the force the tool exerts), FORCE_SCALE_M_PER_N long per newton,
  when there is one and |f_e| >= FORCE_MIN_N.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avic_control.plant.environment import Surface
from avic_control.robot_model import PlanarArm
from avic_control.scenario import Scenario, build_arm, build_environment

FORCE_SCALE_M_PER_N = 0.005   # the force arrow: 5 mm per N (20 N: 10 cm, about half the last link)
FORCE_MIN_N = 1e-3            # no arrow below this (out of contact)
SURFACE_MARGIN_M = 0.05       # the profile reaches this far beyond the path's ends
LINK_WIDTH_M = 0.012
JOINT_DIAMETER_M = 0.025
TOOL_SIZE_M = 0.015
POINT_DIAMETER_M = 0.012
SURFACE_WIDTH_M = 0.004

COLORS = {   # RGBA, 0..1
    "links": (0.55, 0.60, 0.68, 1.0),
    "joints": (0.15, 0.20, 0.30, 1.0),
    "tool": (0.95, 0.60, 0.10, 1.0),
    "surface": (0.35, 0.75, 0.35, 1.0),
    "x_c": (0.20, 0.55, 0.95, 1.0),
    "force": (0.90, 0.20, 0.20, 1.0),
}
KINDS = ("line_strip", "sphere_list", "sphere", "cube", "arrow")


@dataclass(frozen=True)
class Primitive:
    """One drawable thing. name: what it shows (the marker's namespace, a key of COLORS);
    kind: one of KINDS; points: (x, y, z) in base_link, m (a sphere or cube: its centre; an
    arrow: its tail and head); scale: line width (x) for a line strip, diameter (x, y, z) for
    spheres and cubes, (shaft diameter, head diameter, head length) for an arrow."""

    name: str
    kind: str
    points: tuple[tuple[float, float, float], ...]
    scale: tuple[float, float, float]
    color: tuple[float, float, float, float]


def _xyz(p) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), 0.0)


class Scene:
    """What a frame shows of one scenario: the arm's geometry and the surface profile (fixed),
    then per frame the joint angles, the commanded point and the force."""

    def __init__(self, arm: PlanarArm, surface: Surface, s_range: tuple[float, float]):
        self.arm = arm
        self.surface = surface
        self.surface_points = tuple(_xyz(p) for p in surface.polyline(*s_range))

    @classmethod
    def from_scenario(cls, scenario: Scenario, duration_s: float | None = None) -> "Scene":
        """The scenario's arm and surface, the profile over the path of a run of duration_s (None:
        its duration_s) with SURFACE_MARGIN_M beyond each end."""
        surface = build_environment(scenario).surface
        start = np.asarray(scenario.trajectory["start_m"], dtype=float)
        velocity = np.asarray(scenario.trajectory["velocity_m_s"], dtype=float)
        duration = scenario.duration_s if duration_s is None else duration_s
        s0, s1 = surface.coordinate(start), surface.coordinate(start + velocity * duration)
        lo, hi = min(s0, s1) - SURFACE_MARGIN_M, max(s0, s1) + SURFACE_MARGIN_M
        return cls(build_arm(scenario), surface, (lo, hi))

    def primitives(self, q, x_c=None, f_tool=None) -> list[Primitive]:
        """The frame at joint angles q (rad), with the commanded point x_c (m, 2) and the force on
        the tool f_tool (N, 2 or more: its x and y are used) when given."""
        points = self.arm.link_points(np.asarray(q, dtype=float))
        tip = _xyz(points[-1])
        out = [
            Primitive("surface", "line_strip", self.surface_points, (SURFACE_WIDTH_M,) * 3, COLORS["surface"]),
            Primitive("links", "line_strip", tuple(_xyz(p) for p in points), (LINK_WIDTH_M,) * 3, COLORS["links"]),
            Primitive("joints", "sphere_list", tuple(_xyz(p) for p in points[:-1]), (JOINT_DIAMETER_M,) * 3,
                      COLORS["joints"]),
            Primitive("tool", "cube", (tip,), (TOOL_SIZE_M,) * 3, COLORS["tool"]),
        ]
        if x_c is not None:
            out.append(Primitive("x_c", "sphere", (_xyz(x_c),), (POINT_DIAMETER_M,) * 3, COLORS["x_c"]))
        if f_tool is not None:
            f_e = (-float(f_tool[0]), -float(f_tool[1]))
            magnitude = math.hypot(*f_e)
            if magnitude >= FORCE_MIN_N and math.isfinite(magnitude):
                head = (tip[0] + FORCE_SCALE_M_PER_N * f_e[0], tip[1] + FORCE_SCALE_M_PER_N * f_e[1], 0.0)
                out.append(Primitive("force", "arrow", (tip, head), (0.006, 0.014, 0.02), COLORS["force"]))
        return out
