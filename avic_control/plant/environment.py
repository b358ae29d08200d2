"""Environment of sec. 4: a spring surface (Fig. 1/3) with a stepwise stiffness k_e(t).

Contact model (docs/conventions.md): penetration d = (p - origin) . n - offset(s) with n the
inward unit normal (into the material), s = (p - origin) . t the tangential coordinate and
t = (-n_y, n_x); the tool exerts f_e = k_e(t) max(d, 0) n (eq. 37's sign) and the
environment pushes back on it with f_tool = -f_e. The contact law runs at every physics
substep, inside the plant's compiled loop: the kernels below (`stiffness_at`, `penetration`,
`contact_force`) are its one definition, called by these classes and by the plant alike, on
the arrays `StiffnessSchedule.arrays` and `Surface.geometry`. The paper's stiffness changes are
steps; a change may also take a transition time, over which k_e ramps linearly (0: the step).
"""
from __future__ import annotations

import math

import numpy as np

from avic_control.jit import kernel

# Feature parameters each profile takes (Surface keyword arguments besides origin_m, normal).
FEATURE_KEYS = {
    "flat": (),
    "slope": (),
    "crack": ("s_start_m", "s_end_m", "depth_m"),
    "burr": ("s_start_m", "s_end_m", "height_m"),
}
PROFILES = tuple(FEATURE_KEYS)

# Surface.geometry: [origin_x, origin_y, n_x, n_y, s_start, s_end, offset inside [s_start, s_end]].
OX, OY, NX, NY, S_START, S_END, STEP = range(7)


@kernel
def stiffness_at(times, k_e, ramps, t):
    """k_e[i] for the last times[i] <= t (times increasing, times[0] = 0; k_e[0] for t < 0),
    reached linearly from k_e[i-1] over [times[i], times[i] + ramps[i]) when ramps[i] > 0."""
    i = 0
    while i + 1 < times.size and times[i + 1] <= t:
        i += 1
    if i > 0 and t < times[i] + ramps[i]:
        return k_e[i - 1] + (k_e[i] - k_e[i - 1]) * ((t - times[i]) / ramps[i])
    return k_e[i]


@kernel
def stiffness_over(times, k_e, ramps, t):
    """stiffness_at for every entry of the array t."""
    out = np.empty(t.size)
    for k in range(t.size):
        out[k] = stiffness_at(times, k_e, ramps, t[k])
    return out


@kernel
def penetration(geometry, px, py):
    """d = (p - origin) . n - offset(s), s = (p - origin) . t, t = (-n_y, n_x) (m; > 0 inside)."""
    g = geometry
    dx = px - g[OX]
    dy = py - g[OY]
    s = g[NX] * dy - g[NY] * dx
    offset = g[STEP] if g[S_START] <= s <= g[S_END] else 0.0
    return dx * g[NX] + dy * g[NY] - offset


@kernel
def contact_force(geometry, times, k_e, ramps, t, px, py):
    """f_tool = -k_e(t) max(d, 0) n (N, base frame) at tool position p, as a pair (f_x, f_y)."""
    d = penetration(geometry, px, py)
    if d <= 0.0:
        return 0.0, 0.0
    f = stiffness_at(times, k_e, ramps, t) * d
    return f * -geometry[NX], f * -geometry[NY]


class StiffnessSchedule:
    """Stepwise k_e(t) (N/m): k_e[i] on times_s[i] <= t < times_s[i+1].

    The paper's schedules (sec. 4.1-4.4) switch at 3.5/7 s or 4/6 s; the last value holds to
    the end of the run, and t < 0 gets the first value. transitions_s (one per change, i.e.
    per switch time after the first; a number for all; default 0): the change at times_s[i]
    ramps linearly over transitions_s[i-1], which must end before the next switch.
    """

    def __init__(self, times_s, k_e, transitions_s=0.0):
        times = [float(v) for v in times_s]
        values = [float(v) for v in k_e]
        if not times or len(times) != len(values):
            raise ValueError(f"need one stiffness per switch time, got {len(times)} times "
                             f"and {len(values)} stiffnesses")
        if times[0] != 0.0:
            raise ValueError(f"the first switch time must be 0, got {times[0]}")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"switch times must be strictly increasing, got {times}")
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"stiffness must be finite and > 0 N/m, got {values}")
        ramps = ([float(transitions_s)] * (len(times) - 1) if np.ndim(transitions_s) == 0
                 else [float(v) for v in transitions_s])
        if len(ramps) != len(times) - 1:
            raise ValueError(f"need one transition time per stiffness change ({len(times) - 1}), got {len(ramps)}")
        if not all(math.isfinite(r) and r >= 0 for r in ramps):
            raise ValueError(f"transition times must be finite and >= 0 s, got {ramps}")
        late = [r for r, a, b in zip(ramps, times[1:], times[2:]) if a + r > b]
        if late:
            raise ValueError(f"a transition must end by the next switch, got {ramps} for switches at {times[1:]}")
        self.times_s = tuple(times)
        self.k_e = tuple(values)
        self.transitions_s = tuple(ramps)
        self.arrays = (np.array(times), np.array(values), np.array([0.0, *ramps]))  # for the kernels

    @property
    def switch_times(self) -> tuple[float, ...]:
        """The times (s) at which k_e changes, i.e. every time after the first."""
        return self.times_s[1:]

    def __call__(self, t: float) -> float:
        return float(stiffness_at(*self.arrays, float(t)))

    def over(self, t) -> np.ndarray:
        """k_e at each time of the array t (s)."""
        return stiffness_over(*self.arrays, np.asarray(t, dtype=float))

    def __repr__(self) -> str:
        return (f"StiffnessSchedule(times_s={list(self.times_s)}, k_e={list(self.k_e)}, "
                f"transitions_s={list(self.transitions_s)})")


class Surface:
    """Height field along a fixed inward unit normal n (sec. 4 profiles, Fig. 8-10).

    offset(s) moves the surface along n: `flat` and `slope` are straight lines (the slope's
    normal is simply not an axis), `crack` is a sharp-edged groove, offset = +depth_m on
    [s_start_m, s_end_m] (the surface recedes into the material), `burr` a sharp-edged bump,
    offset = -height_m on the same kind of interval. The normal is normalised here.
    """

    def __init__(self, profile: str, origin_m, normal, s_start_m: float | None = None,
                 s_end_m: float | None = None, depth_m: float | None = None,
                 height_m: float | None = None):
        if profile not in PROFILES:
            raise ValueError(f"unknown surface profile {profile!r}, expected one of {PROFILES}")
        origin = np.asarray(origin_m, dtype=float)
        n = np.asarray(normal, dtype=float)
        if origin.shape != (2,) or n.shape != (2,):
            raise ValueError("origin_m and normal must be 2-vectors")
        norm = math.hypot(n[0], n[1])
        if not norm > 0 or not math.isfinite(norm):
            raise ValueError(f"surface normal must be finite and non-zero, got {n.tolist()}")
        self.profile = profile
        self.origin = origin
        self.normal = n / norm
        self.tangent = np.array([-self.normal[1], self.normal[0]])
        self.s_start, self.s_end, self.step = self._feature(profile, s_start_m, s_end_m,
                                                            depth_m, height_m)
        self.geometry = np.array([origin[0], origin[1], self.normal[0], self.normal[1],
                                  self.s_start, self.s_end, self.step])  # for the kernels

    @staticmethod
    def _feature(profile, s_start, s_end, depth, height) -> tuple[float, float, float]:
        """(s_start, s_end, offset inside) of the crack/burr; zero width and offset otherwise."""
        given = {"s_start_m": s_start, "s_end_m": s_end, "depth_m": depth, "height_m": height}
        needed = FEATURE_KEYS[profile]
        extra = [k for k, v in given.items() if v is not None and k not in needed]
        missing = [k for k in needed if given[k] is None]
        if extra:
            raise ValueError(f"a {profile} surface takes no {', '.join(extra)}")
        if missing:
            raise ValueError(f"a {profile} surface needs {', '.join(missing)}")
        if not needed:
            return 0.0, 0.0, 0.0
        size = float(given[needed[2]])
        if not float(s_start) < float(s_end):
            raise ValueError(f"{profile}: need s_start_m < s_end_m, got {s_start} >= {s_end}")
        if not size > 0:
            raise ValueError(f"{profile}: {needed[2]} must be > 0, got {size}")
        return float(s_start), float(s_end), size if profile == "crack" else -size

    def offset(self, s: float) -> float:
        """Surface displacement along n at tangential coordinate s (m), sharp edges included."""
        return self.step if self.s_start <= s <= self.s_end else 0.0

    def polyline(self, s_min: float, s_max: float) -> np.ndarray:
        """The profile between tangential coordinates s_min < s_max (m) as (N, 2) points in
        base_link, m, its crack or burr with vertical edges (two points at each edge)."""
        s = [s_min] + [e for e in (self.s_start, self.s_end) if s_min < e < s_max and self.step] + [s_max]
        points = []
        for a, b in zip(s[:-1], s[1:]):
            depth = self.offset(0.5 * (a + b))
            points += [self.origin + a * self.tangent + depth * self.normal,
                       self.origin + b * self.tangent + depth * self.normal]
        return np.array(points)

    def coordinate(self, p) -> float:
        """s of point p: its tangential coordinate (m) from the origin."""
        return float((np.asarray(p, dtype=float) - self.origin) @ self.tangent)

    def penetration(self, p) -> float:
        """d = (p - origin) . n - offset(s), m; > 0 inside the material."""
        return float(penetration(self.geometry, float(p[0]), float(p[1])))


class Environment:
    """The surface with its stiffness schedule: the spring of Fig. 3."""

    def __init__(self, surface: Surface, schedule: StiffnessSchedule):
        self.surface = surface
        self.schedule = schedule

    @property
    def contact_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(geometry, times, k_e, ramps): the arguments of `contact_force`, which the plant's compiled
        substep loop evaluates itself instead of calling force_on_tool."""
        return (self.surface.geometry, *self.schedule.arrays)

    def force_on_tool(self, t: float, p) -> np.ndarray:
        """f_tool = -k_e(t) max(d, 0) n (N, base frame): what the F/T sensor measures."""
        return np.array(contact_force(*self.contact_model, float(t), float(p[0]), float(p[1])))

    def exerted_force(self, t: float, p) -> np.ndarray:
        """f_e = k_e(t) max(d, 0) n = -f_tool (N): the force the tool exerts (eq. 37)."""
        return -self.force_on_tool(t, p)

    def in_contact(self, p) -> bool:
        return self.surface.penetration(p) > 0.0
