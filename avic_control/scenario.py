"""Scenario files: the four test cases of sec. 4 (flat, slope, crack, burr) or any user YAML.

A scenario is `config/scenarios/NAME.yaml` (or a path), merged over the robot defaults of
`config/robot.yaml` through its optional `robot:` section, with `--set`-style dotted
overrides applied before validation. Validation errors name the file and the dotted key.
"""
from __future__ import annotations

import copy
import math
import numbers
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from avic_control import yaml_loader
from avic_control.plant.environment import FEATURE_KEYS, PROFILES, Environment, StiffnessSchedule, Surface
from avic_control.robot_model import PlanarArm
from avic_control.timebase import period_ns_at, period_ns_of, seconds

# Keys of every section; None marks a top-level scalar. `robot` is checked against robot.yaml.
SCHEMA: dict[str, tuple[str, ...] | None] = {
    "description": None,
    "duration_s": None,
    "control_period_s": None,
    "surface": ("profile", "origin_m", "normal", "s_start_m", "s_end_m", "depth_m", "height_m"),
    "stiffness": ("times_s", "k_e_N_m", "transition_s"),
    "trajectory": ("start_m", "velocity_m_s", "q_seed_rad"),
    "force": ("desired_N", "contact_threshold_N"),
    "classical": ("M", "B", "K", "k_e_nominal"),
    "avic": ("M", "B", "K_free", "gamma", "delta_x_e_m"),
    "ik": ("kappa_m", "lambda_max_m", "k1", "mu"),
    "sensor": ("noise_std_N", "bias", "seed", "rated_force_N", "cutoff_hz", "gravity_compensation"),
    "robot": None,
}
OPTIONAL = ("description", "robot")
# Keys a `robot:` section may add although robot.yaml need not have them.
OPTIONAL_ROBOT_KEYS = (("arm", "com_m"), ("arm", "inertia_kg_m2"))
# robot.yaml sections whose lists are per joint (checked against the arm's n at load).
PER_JOINT_SECTIONS = ("friction", "servo")
# The most control steps a run may have: a batch run keeps 324 bytes a step (RunLog, 3R arm),
# so at most ~320 MB; at 1 ms, 1000 s, far beyond any shipped path (Scenario.max_duration_s).
MAX_STEPS = 1_000_000


class ScenarioError(ValueError):
    """An invalid scenario file or override; the message names the file and the key."""


def config_dir() -> Path:
    """The config directory: $AVIC_CONFIG_DIR, else the repo's `config/` (editable install),
    else `<prefix>/share/avic/config` for the prefix this module is installed in (pip or
    colcon; colcon's install/avic prefix is not sys.prefix), else `<sys.prefix>/share/avic/config`.
    """
    env = os.environ.get("AVIC_CONFIG_DIR")
    if env:
        return Path(env)
    package = Path(__file__).resolve().parent
    candidates = [package.parent / "config"]
    if len(package.parents) > 3:  # <prefix>/lib/pythonX.Y/site-packages/avic_control
        candidates.append(package.parents[3] / "share" / "avic" / "config")
    candidates.append(Path(sys.prefix) / "share" / "avic" / "config")
    for path in candidates:
        if (path / "scenarios").is_dir():
            return path
    raise FileNotFoundError("no avic config directory; set AVIC_CONFIG_DIR or install the package "
                            f"(looked in {', '.join(map(str, candidates))})")


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of the shipped scenarios, config/scenarios/*.yaml, by name."""
    out = []
    for path in sorted((config_dir() / "scenarios").glob("*.yaml")):
        description = _read_yaml(path).get("description", "")
        out.append((path.stem, description if isinstance(description, str) else ""))
    return out


def parse_overrides(pairs: Iterable[str]) -> dict[str, Any]:
    """`["avic.gamma=[0.1,1e-2]", ...]` (the CLI's --set, the nodes' `set`) -> {dotted key: value},
    each value read by yaml_loader (YAML 1.2 scalars: 1e-2 a number, 4:20 a string)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = yaml_loader.load(value, f"--set {pair!r}")
        except yaml_loader.YamlError as exc:
            raise ScenarioError(f"--set {pair!r}: the value is not YAML: {exc.problem}") from None
    return out


def rate_override(rate_hz: float) -> dict[str, float]:
    """The override that runs a scenario at rate_hz: {"control_period_s": 1 / rate_hz}, for
    a rate whose period is a whole number of ns (1000, 500, 250, 200 Hz, ...; timebase.period_ns_at)."""
    try:
        return {"control_period_s": seconds(period_ns_at(rate_hz))}
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (sec. 4). Each section is a dict with the keys of SCHEMA and typed
    values: floats, read-only float arrays for vectors (diagonal gains per task axis x, y,
    broadcast from a scalar), an int seed. `surface` holds Surface's keyword arguments (unit
    normal), `robot` the merged robot configuration, `raw` the merged dict as loaded (for
    recording).

    trajectory: start_m (2,), velocity_m_s (2,), q_seed_rad (n,)
    force: desired_N, contact_threshold_N
    classical: M, B, K (2,), k_e_nominal            (PBIC, sec. 4.1, eq. 20/26)
    avic: M, B, K_free, gamma (2,), delta_x_e_m      (eq. 31-35)
    ik: kappa_m, lambda_max_m, k1, mu                (eq. 7, 11, 8)
    sensor: noise_std_N, bias (6,), seed, rated_force_N, cutoff_hz

    period_ns is the control period in integer ns (the file's control_period_s, a whole number
    of ns: timebase.period_ns_of), the one name of the period everywhere in the code.
    """

    name: str
    description: str
    duration_s: float
    period_ns: int
    surface: dict
    stiffness: StiffnessSchedule
    trajectory: dict
    force: dict
    classical: dict
    avic: dict
    ik: dict
    sensor: dict
    robot: dict
    source: Path
    raw: dict

    @property
    def stiffness_times(self) -> tuple[float, ...]:
        return self.stiffness.times_s

    @property
    def stiffness_values(self) -> tuple[float, ...]:
        return self.stiffness.k_e

    @property
    def max_duration_s(self) -> float:
        """The longest meaningful run (s): until the contact point leaves the arm's reach
        (_reach_end_s; flat, crack, burr ~14 s, slope ~34 s), at most MAX_STEPS steps. Past
        it the stretched-out arm loses the surface (flat for 30 s: contact lost 50 %, 300 N
        retracts, w down to 0.29 cm^2). The stiffness schedule bounds nothing: its last k_e
        holds on."""
        return min(_reach_end_s(self), (MAX_STEPS - 1) * self.period_s)

    @property
    def period_s(self) -> float:
        """The control period in s, seconds(period_ns), for the equations written in seconds."""
        return seconds(self.period_ns)

    def steps(self, requested: float | None = None) -> int:
        """The number of steps of a run asked for `requested` (run_duration, validated)."""
        return self.steps_in(self.run_duration(requested))

    def steps_in(self, duration_s: float) -> int:
        """Steps 0..n-1 stamped k * period_ns, the last at or before duration_s (1.5 ms at 1 ms:
        steps 0, 1). The one formula of the batch run, the nodes and the recording check."""
        return round(duration_s * 1e9) // self.period_ns + 1

    def run_duration(self, requested: float | None = None) -> float:
        """The duration (s) of a run asked for `requested`: None or 0 mean duration_s; else
        finite, > 0 and <= max_duration_s, or ValueError naming the limit."""
        if requested is None or requested == 0:
            return self.duration_s
        if not math.isfinite(requested) or requested < 0:
            raise ValueError(f"must be a finite number of seconds > 0 (0: the scenario's duration_s, "
                             f"{self.duration_s:g} s), got {requested}")
        limit = self.max_duration_s
        if requested <= limit:
            return float(requested)
        if limit < _reach_end_s(self):
            why = f"{MAX_STEPS:,} steps of {self.period_s:g} s, the most a run may have"
        else:
            why = f"where its path leaves the arm's reach, {_reach_m(self):.3f} m"
        raise ValueError(f"{requested:g} s is past {self.name}'s longest meaningful run, "
                         f"{math.floor(limit * 1e3) / 1e3:.3f} s ({why})")


def load_scenario(name_or_path: str | os.PathLike,
                  overrides: dict[str, Any] | None = None) -> Scenario:
    """Load, merge, override and validate a scenario: a name in config/scenarios or a path."""
    path = _scenario_path(name_or_path)
    data = _read_yaml(path)
    robot_path = config_dir() / "robot.yaml"
    if not robot_path.is_file():
        raise ScenarioError(f"robot defaults not found: {robot_path}")
    robot = _read_yaml(robot_path)
    unknown = [k for k in data if k not in SCHEMA]
    if unknown:
        raise ScenarioError(f"{path}: unknown key(s) {', '.join(unknown)}; "
                            f"expected {', '.join(SCHEMA)}")
    _check_robot_keys(data.get("robot") or {}, robot, path, "robot")
    data["robot"] = _deep_merge(robot, data.get("robot") or {})
    for key, value in (overrides or {}).items():
        _apply_override(data, key, value, path)
    return _validate(data, path, robot_path)


def build_environment(scenario: Scenario) -> Environment:
    return Environment(Surface(**scenario.surface), scenario.stiffness)


def build_arm(scenario: Scenario) -> PlanarArm:
    arm = scenario.robot["arm"]
    return PlanarArm.from_lengths(arm["lengths_m"], arm["masses_kg"], arm.get("com_m"),
                                  arm.get("inertia_kg_m2"), arm["joint_limits_rad"])


def _scenario_path(name_or_path) -> Path:
    text = os.fspath(name_or_path)
    if isinstance(name_or_path, os.PathLike) or os.sep in text or text.endswith((".yaml", ".yml")):
        path = Path(text)
        if not path.is_file():
            raise ScenarioError(f"scenario file not found: {path}")
        return path
    path = config_dir() / "scenarios" / f"{text}.yaml"
    if not path.is_file():
        names = ", ".join(name for name, _ in list_scenarios())
        raise ScenarioError(f"unknown scenario {text!r}; available: {names}")
    return path


def _read_yaml(path: Path) -> dict:
    """The file's mapping (yaml_loader: a key twice is refused, naming it and its lines)."""
    try:
        data = yaml_loader.read(path)
    except yaml_loader.YamlError as exc:
        raise ScenarioError(f"{path}{'' if exc.line is None else f', line {exc.line}'}: "
                            f"invalid YAML: {exc.problem}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: expected a mapping at the top level")
    return data


def _deep_merge(base: dict, update: dict) -> dict:
    """A copy of base with update merged in: mappings recursively, anything else replaced."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _check_robot_keys(section: dict, defaults: dict, path: Path, prefix: str) -> None:
    """Every key of a scenario's robot section must exist in robot.yaml (catches typos)."""
    if not isinstance(section, dict):
        raise ScenarioError(f"{path}: {prefix}: expected a mapping")
    for key, value in section.items():
        dotted = f"{prefix}.{key}"
        if tuple(dotted.split(".")[1:]) in OPTIONAL_ROBOT_KEYS:
            continue
        if key not in defaults:
            raise ScenarioError(f"{path}: unknown key {dotted} (not in robot.yaml)")
        if isinstance(value, dict) and isinstance(defaults[key], dict):
            _check_robot_keys(value, defaults[key], path, dotted)


def _apply_override(data: dict, key: str, value, path: Path) -> None:
    parts = key.split(".")
    top = parts[0]
    if top not in SCHEMA:
        known = False
    elif top == "robot":
        known = tuple(parts[1:]) in OPTIONAL_ROBOT_KEYS or _has_path(data, parts)
    else:
        fields = SCHEMA[top]
        known = len(parts) == 1 or (fields is not None and len(parts) == 2 and parts[1] in fields)
    if not known:
        raise ScenarioError(f"{path}: unknown override key {key!r}")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ScenarioError(f"{path}: override {key!r}: {part} is not a mapping")
    node[parts[-1]] = value


def _has_path(data: dict, parts: list[str]) -> bool:
    node = data
    for part in parts:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


class _Section:
    """Typed reads of one mapping with errors naming the file and the dotted key."""

    def __init__(self, path: Path, value, name: str, fields: tuple[str, ...] | None = None):
        if not isinstance(value, dict):
            raise ScenarioError(f"{path}: {name}: missing or not a mapping")
        unknown = [k for k in value if fields is not None and k not in fields]
        if unknown:
            dotted = ", ".join(f"{name}.{k}" for k in unknown)
            raise ScenarioError(f"{path}: unknown key(s) {dotted}; expected {', '.join(fields)}")
        self.path, self.data = path, value
        self.prefix = f"{name}." if name else ""

    @classmethod
    def of(cls, path: Path, data: dict, name: str) -> "_Section":
        return cls(path, data.get(name), name, SCHEMA[name])

    def error(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {self.prefix}{key}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str):
        if key not in self.data:
            raise self.error(key, "missing")
        return self.data[key]

    def num(self, key: str, low: float | None = None, high: float | None = None,
            strict: bool = True) -> float:
        """A finite number, > low (>= low if not strict) and <= high."""
        value = self.raw(key)
        if not _is_number(value):
            raise self.error(key, f"expected a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.error(key, f"must be finite, got {value!r}")
        if low is not None and (x <= low if strict else x < low):
            raise self.error(key, f"must be {'>' if strict else '>='} {low}, got {x}")
        if high is not None and x > high:
            raise self.error(key, f"must be <= {high}, got {x}")
        return x

    def vec(self, key: str, n: int, what: str, low: float | None = None, strict: bool = True,
            scalar_ok: bool = False) -> np.ndarray:
        """A finite (n,) vector (a scalar is broadcast if scalar_ok), read-only."""
        value = self.raw(key)
        if not _numbers(value):
            raise self.error(key, f"expected {n} numbers ({what}), got {value!r}")
        arr = np.asarray(value, dtype=float)
        if scalar_ok and arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise self.error(key, f"expected {n} values ({what}), got {_count(value)}: {value!r}")
        if not np.all(np.isfinite(arr)):
            raise self.error(key, f"must be finite, got {value!r}")
        if low is not None and np.any(arr <= low if strict else arr < low):
            op = ">" if strict else ">="
            raise self.error(key, f"every entry must be {op} {low}, got {arr.tolist()}")
        arr.flags.writeable = False
        return arr


def _count(value) -> int:
    return len(value) if isinstance(value, (list, tuple)) else 1


def _reach_m(scenario: Scenario) -> float:
    return float(np.sum(scenario.robot["arm"]["lengths_m"]))


def _reach_end_s(scenario: Scenario) -> float:
    """First t >= 0 at which the contact point leaves the arm's reach, |p(t)| = sum of the link
    lengths (inf if never: a standing path). p(t) = start + velocity t, pushed along the inward
    normal n by what the tool's depth ranges over: the penetration f_d / k_e (stiffest to
    softest k_e) plus a crack's depth or minus a burr's height, taken all along the path
    (conservative: the crack's end comes 0.2 s before the flat's). |p|^2 is convex in the
    depth, so the two extreme depths bound every one between."""
    reach = _reach_m(scenario)
    start, velocity = scenario.trajectory["start_m"], scenario.trajectory["velocity_m_s"]
    normal, surface = scenario.surface["normal"], scenario.surface
    feature = surface.get("depth_m", 0.0) - surface.get("height_m", 0.0)
    f_d, k_e = scenario.force["desired_N"], scenario.stiffness_values
    end = math.inf
    for depth in (min(feature, 0.0) + f_d / max(k_e), max(feature, 0.0) + f_d / min(k_e)):
        p0 = start + depth * normal  # |p0 + v t|^2 = reach^2: a t^2 + 2 b t + c = 0, c < 0 inside
        a, b, c = velocity @ velocity, p0 @ velocity, p0 @ p0 - reach ** 2
        if c >= 0:
            return 0.0
        if a > 0:
            end = min(end, (-b + math.sqrt(b * b - a * c)) / a)
    return end


def _is_number(value) -> bool:
    """An int or a float as YAML gives them; not a bool, not a string such as "20"."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _numbers(value) -> bool:
    """A number or a (nested) list of numbers (_is_number)."""
    if isinstance(value, (list, tuple)):
        return all(_numbers(v) for v in value)
    return _is_number(value)


def _check_numeric(path: Path, section: dict, prefix: str) -> None:
    """Every value of a robot section is numbers (robot.yaml has no other kind of value); None
    only where OPTIONAL_ROBOT_KEYS allows it (com_m, inertia_kg_m2: the thin-rod default)."""
    for key, value in section.items():
        dotted = f"{prefix}.{key}"
        if isinstance(value, dict):
            _check_numeric(path, value, dotted)
        elif not (_numbers(value) or (value is None and tuple(dotted.split(".")[1:]) in OPTIONAL_ROBOT_KEYS)):
            raise ScenarioError(f"{path}: {dotted}: expected numbers, got {value!r}")


def _validate(data: dict, path: Path, robot_path: Path) -> Scenario:
    missing = [k for k in SCHEMA if k not in OPTIONAL and k not in data]
    if missing:
        raise ScenarioError(f"{path}: missing key(s) {', '.join(missing)}")
    raw = copy.deepcopy(data)
    top = _Section(path, data, "")
    duration = top.num("duration_s", low=0.0)
    try:
        period_ns = period_ns_of(top.num("control_period_s", low=0.0, high=duration))
    except ValueError as exc:
        raise ScenarioError(f"{path}: control_period_s: {exc}") from None
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"{path}: description: expected a string")

    try:
        robot, n = _validate_robot(path, data)
    except ScenarioError as exc:
        raise ScenarioError(f"{exc} (robot: {robot_path} merged with the scenario's robot "
                            "section)") from None
    surface = _validate_surface(_Section.of(path, data, "surface"))
    stiffness = _validate_stiffness(_Section.of(path, data, "stiffness"))

    sec = _Section.of(path, data, "trajectory")
    q_seed = sec.vec("q_seed_rad", n, f"one per joint of the {n}R arm")
    limits = np.asarray(robot["arm"]["joint_limits_rad"], dtype=float)
    outside = np.flatnonzero((q_seed < limits[:, 0]) | (q_seed > limits[:, 1]))
    if outside.size:
        raise sec.error("q_seed_rad",
                        f"joint(s) {(outside + 1).tolist()} outside robot.arm.joint_limits_rad")
    trajectory = {"start_m": sec.vec("start_m", 2, "x, y"),
                  "velocity_m_s": sec.vec("velocity_m_s", 2, "x, y"), "q_seed_rad": q_seed}

    sec = _Section.of(path, data, "force")
    desired = sec.num("desired_N", low=0.0)
    force = {"desired_N": desired,
             "contact_threshold_N": sec.num("contact_threshold_N", low=0.0, high=desired,
                                            strict=False)}

    axes = "task axes x, y"
    sec = _Section.of(path, data, "classical")
    classical = {"M": sec.vec("M", 2, axes, low=0.0, scalar_ok=True),
                 "B": sec.vec("B", 2, axes, low=0.0, scalar_ok=True),
                 "K": sec.vec("K", 2, axes, low=0.0, strict=False, scalar_ok=True),
                 "k_e_nominal": sec.num("k_e_nominal", low=0.0)}

    sec = _Section.of(path, data, "avic")
    avic = {"M": sec.vec("M", 2, axes, low=0.0, scalar_ok=True),
            "B": sec.vec("B", 2, axes, low=0.0, scalar_ok=True),
            "K_free": sec.vec("K_free", 2, axes, low=0.0, strict=False, scalar_ok=True),
            "gamma": sec.vec("gamma", 2, axes, low=0.0, strict=False, scalar_ok=True),
            "delta_x_e_m": sec.num("delta_x_e_m", low=0.0)}

    sec = _Section.of(path, data, "ik")
    ik = {"kappa_m": sec.num("kappa_m", low=0.0),
          "lambda_max_m": sec.num("lambda_max_m", low=0.0, strict=False),
          "k1": sec.num("k1", low=0.0, high=1.0, strict=False),
          "mu": sec.num("mu", low=0.0, strict=False)}

    sec = _Section.of(path, data, "sensor")
    seed = sec.raw("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise sec.error("seed", f"expected an integer >= 0, got {seed!r}")
    nyquist = 0.5 / seconds(period_ns)
    cutoff = sec.num("cutoff_hz", low=0.0)
    if cutoff >= nyquist:
        raise sec.error("cutoff_hz",
                        f"must be below the Nyquist frequency {nyquist:g} Hz of control_period_s")
    compensation = sec.raw("gravity_compensation") if sec.has("gravity_compensation") else True
    if not isinstance(compensation, bool):
        raise sec.error("gravity_compensation", f"expected true or false, got {compensation!r}")
    sensor = {"noise_std_N": sec.num("noise_std_N", low=0.0, strict=False),
              "bias": sec.vec("bias", 6, "Fx, Fy, Fz, Tx, Ty, Tz"), "seed": seed,
              "rated_force_N": sec.num("rated_force_N", low=0.0), "cutoff_hz": cutoff,
              "gravity_compensation": compensation}

    scenario = Scenario(path.stem, description, duration, period_ns, surface, stiffness, trajectory,
                        force, classical, avic, ik, sensor, robot, path, raw)
    try:
        scenario.run_duration(duration)
    except ValueError as exc:
        raise top.error("duration_s", str(exc)) from None
    late = [t for t in stiffness.switch_times if t >= scenario.max_duration_s]
    if late:
        raise ScenarioError(f"{path}: stiffness.times_s: switch(es) at {late} s come after the longest "
                            f"meaningful run, {scenario.max_duration_s:.3f} s (Scenario.max_duration_s)")
    return scenario


def _validate_robot(path: Path, data: dict) -> tuple[dict, int]:
    robot = data["robot"]
    if not isinstance(robot, dict):
        raise ScenarioError(f"{path}: robot: expected a mapping")
    _check_numeric(path, robot, "robot")
    sec = _Section(path, robot.get("arm"), "robot.arm")
    lengths = sec.vec("lengths_m", _count(sec.raw("lengths_m")), "link lengths", low=0.0)
    n = lengths.size
    if n < 2:
        raise sec.error("lengths_m", f"a planar arm with a 2-D task needs >= 2 links, got {n}")
    sec.vec("masses_kg", n, f"one per link of the {n}R arm", low=0.0)
    try:
        limits = np.asarray(sec.raw("joint_limits_rad"), dtype=float)
    except (TypeError, ValueError):
        limits = np.empty(0)
    if (limits.shape != (n, 2) or not np.all(np.isfinite(limits))
            or np.any(limits[:, 0] >= limits[:, 1])):
        raise sec.error("joint_limits_rad", f"expected {n} finite [lower, upper] pairs with "
                                            f"lower < upper, got {sec.raw('joint_limits_rad')!r}")
    for key, low in (("com_m", None), ("inertia_kg_m2", 0.0)):
        if sec.has(key) and sec.raw(key) is not None:
            sec.vec(key, n, f"one per link of the {n}R arm", low=low)
    for section in PER_JOINT_SECTIONS:
        for key, value in (robot.get(section) or {}).items():
            if isinstance(value, list) and len(value) != n:
                raise ScenarioError(f"{path}: robot.{section}.{key}: expected {n} values "
                                    f"(one per joint of the {n}R arm), got {len(value)}")
    gravity = np.asarray(robot.get("gravity_m_s2", ()), dtype=float)
    if gravity.shape != (2,) or not np.all(np.isfinite(gravity)):
        raise ScenarioError(f"{path}: robot.gravity_m_s2: expected an in-plane [gx, gy]")
    sec = _Section(path, robot.setdefault("tool", {"mass_kg": 0.0, "com_m": [0.0, 0.0]}), "robot.tool",
                   ("mass_kg", "com_m"))
    robot["tool"] = {"mass_kg": sec.num("mass_kg", low=0.0, strict=False),
                     "com_m": sec.vec("com_m", 2, "x, y in ft_sensor")}
    return robot, n


def _validate_surface(sec: _Section) -> dict:
    profile = sec.raw("profile")
    if profile not in PROFILES:
        raise sec.error("profile",
                        f"unknown profile {profile!r}, expected one of {', '.join(PROFILES)}")
    normal = sec.vec("normal", 2, "inward normal x, y")
    norm = float(np.hypot(*normal))
    if norm == 0:
        raise sec.error("normal", "must be non-zero")
    unit = normal / norm
    unit.flags.writeable = False
    surface = {"profile": profile, "origin_m": sec.vec("origin_m", 2, "x, y"), "normal": unit}
    for key in FEATURE_KEYS["crack"] + FEATURE_KEYS["burr"]:
        if sec.has(key) and key not in FEATURE_KEYS[profile]:
            raise sec.error(key, f"not used by a {profile} surface")
    for key in FEATURE_KEYS[profile]:
        surface[key] = sec.num(key, low=0.0) if key in ("depth_m", "height_m") else sec.num(key)
    if profile in ("crack", "burr") and not surface["s_start_m"] < surface["s_end_m"]:
        raise sec.error("s_end_m",
                        f"must be > s_start_m ({surface['s_start_m']}), got {surface['s_end_m']}")
    return surface


def _validate_stiffness(sec: _Section) -> StiffnessSchedule:
    times = sec.vec("times_s", _count(sec.raw("times_s")), "switch times")
    k_e = sec.vec("k_e_N_m", times.size, "one stiffness per switch time", low=0.0)
    if times.size == 0 or times[0] != 0 or np.any(np.diff(times) <= 0):
        raise sec.error("times_s", f"must start at 0 and increase strictly, got {times.tolist()}")
    transitions = 0.0   # optional: the paper's changes are steps
    if sec.has("transition_s"):
        transitions = (sec.num("transition_s", low=0.0, strict=False) if _is_number(sec.raw("transition_s"))
                       else sec.vec("transition_s", times.size - 1, "one per stiffness change", low=0.0, strict=False))
    try:
        return StiffnessSchedule(times, k_e, transitions)
    except ValueError as exc:
        raise sec.error("transition_s", str(exc)) from None
