"""The run metadata of a recording: the `avic_run` record written when the run starts
(scenario, node parameters, package version, git commit, start time) and `avic_run_end`
written when it closes (how it ended), string -> string as MCAP requires; read back, they
rebuild the run's exact scenario for its metrics and figures."""
from __future__ import annotations

import functools
import json
import subprocess
import tempfile
import warnings
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import yaml

from avic_control.scenario import load_scenario


RUN_METADATA = "avic_run"
RUN_END_METADATA = "avic_run_end"
METADATA_FORMAT = "avic_run/1"
QUEUE_OVERFLOW = "queue_overflow"
"""avic_run_end key of a recorder composed in the chain's process (avic_sim.recording.feed):
JSON {topic: messages its full queue could not take}; absent or {} when it took every one."""
RUN_STOPPED = "run_stopped"
"""avic_run_end key of a run the recorder closed before its end with no failure said: a stop
request (SIGINT, Ctrl-C, or SIGTERM), named as "SIGINT"; steps_missing then counts up to the
last step every stamped topic holds (RUN_END_NS). Absent when the run reached its end or failed."""


@functools.lru_cache(maxsize=1)
def _git_info() -> tuple[str, str]:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5, check=True).stdout
        return commit or "unknown", "true" if status.strip() else "false"
    except (OSError, subprocess.SubprocessError):
        return "unknown", "unknown"


def package_version() -> str:
    try:
        return version("avic")
    except PackageNotFoundError:
        return "unknown"


def metadata_json(obj) -> str:
    """JSON text of a metadata value (numpy arrays and scalars, Paths as strings; keys sorted)."""
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    return json.dumps(obj, default=default, sort_keys=True)


def run_metadata(scenario=None, controller: str | None = None, ik: str | None = None,
                 nodes: dict | None = None, source: str = "ros", start_time: datetime | None = None,
                 **extra) -> dict[str, str]:
    """The `avic_run` metadata record (string -> string, as MCAP requires).

    scenario: an avic_control.scenario.Scenario (its merged raw dict is stored, so analysis
    rebuilds the exact scenario, overrides included) or a scenario name. nodes: every node's
    parameters, {node name: {parameter: value}}, stored as JSON. extra: more keys (str()'d,
    dicts and lists as JSON), e.g. wall_time_s.
    """
    commit, dirty = _git_info()
    start = start_time or datetime.now(timezone.utc)
    out = {
        "format": METADATA_FORMAT,
        "source": source,
        "scenario": getattr(scenario, "name", scenario) or "",
        "controller": controller or "",
        "ik": ik or "",
        "nodes": metadata_json(nodes or {}),
        "package_version": package_version(),
        "git_commit": commit,
        "git_dirty": dirty,
        "start_time": start.isoformat(timespec="milliseconds"),
    }
    if hasattr(scenario, "raw"):
        out["scenario_raw"] = metadata_json(scenario.raw)
        out["control_period_s"] = repr(float(scenario.period_s))
    for key, value in extra.items():
        out[key] = value if isinstance(value, str) else metadata_json(value) if isinstance(value, (dict, list, tuple)) \
            else repr(value) if isinstance(value, float) else str(value)
    return out


def parse_run_metadata(metadata: dict[str, dict[str, str]]) -> dict:
    """avic_run (and avic_run_end, which wins) with the JSON fields decoded."""
    run = dict(metadata.get(RUN_METADATA, {}))
    run.update(metadata.get(RUN_END_METADATA, {}))
    for key in ("nodes", "scenario_raw"):
        if key in run:
            run[key] = json.loads(run[key])
    for key in ("wall_time_s", "control_period_s", "stop_after_s"):
        if run.get(key) not in (None, ""):
            run[key] = float(run[key])
    return run


def scenario_from_metadata(run: dict):
    """The Scenario a recording was made with: its stored raw dict through load_scenario
    (same validation and defaults), else the shipped scenario of that name."""
    raw, name = run.get("scenario_raw"), run.get("scenario") or "recorded"
    if raw is None:
        if not run.get("scenario"):
            raise ValueError("the recording has no avic_run metadata naming its scenario")
        warnings.warn(f"recording has no scenario_raw; using the shipped scenario {name!r}", stacklevel=2)
        return load_scenario(name)

    with tempfile.TemporaryDirectory(prefix="avic-scenario-") as tmp:
        path = Path(tmp) / f"{name}.yaml"
        path.write_text(yaml.safe_dump(raw, sort_keys=False))
        return load_scenario(path)
