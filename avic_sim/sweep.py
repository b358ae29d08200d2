"""`avic sweep`: batch runs over a grid of scenario keys, on Dask, into one resumable table.

Each point of the grid (the product of the `--grid` axes) is one batch run (simulator.run) of
the scenario with the point's values as overrides; its row holds the axis values, the metrics
(metrics.json's keys, flattened: `force.overshoot_N.0`, ...), whether stability.check_gamma
finds its gamma stable (AVIC; an unstable point is run all the same, since the map is the
point, unless --only-stable refuses the grid) and its status. The table is DIR/sweep.parquet
(pyarrow) and DIR/sweep.csv, rewritten (to a temporary file, then renamed) at most once a
second while the sweep runs and at its end or interruption, so an interrupted sweep resumes:
points already in the table are skipped. The sweep itself
(scenario, controller, IK, --set, axes) is in the Parquet metadata; resuming another sweep
into the same DIR is refused.

Why Dask (dask.distributed): the runs are independent, seconds long and numpy/numba-bound, so
a pool of worker processes is what they need; distributed gives that on this machine with no
set-up (an embedded LocalCluster, one single-threaded worker per core, everything on
127.0.0.1, its dashboard on a free port), and the same code on a cluster (`--scheduler tcp://HOST:PORT`), with futures
completed in any order for the progress bar.
"""
from __future__ import annotations

import itertools
import json
import math
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
import yaml
from dask.distributed import Client, LocalCluster, as_completed
from tqdm import tqdm

from avic_control.scenario import ScenarioError, load_scenario
from avic_control.stability import UnstableGammaError, check_gamma
from avic_sim.simulator import run, run_metrics

ALIASES = {"gamma": "avic.gamma", "B": "avic.B", "M": "avic.M", "transition_s": "stiffness.transition_s"}
"""Short axis names for the parameters swept most (any dotted scenario key works too)."""
TABLE, CSV, META_KEY = "sweep.parquet", "sweep.csv", b"avic_sweep"


class SweepError(ValueError):
    """A grid, a resume or a scheduler that cannot be used: a usage error (exit code 2)."""


@dataclass(frozen=True)
class Axis:
    key: str          # dotted scenario key
    values: tuple


def parse_axis(text: str) -> Axis:
    """`KEY=START:STOP:N` (N values, both ends included) or `KEY=V1,V2,...` (YAML values)."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or not name or not spec.strip():
        raise SweepError(f"--grid {text!r}: expected KEY=START:STOP:N or KEY=V1,V2,...")
    key = ALIASES.get(name, name)
    if spec.count(":") == 2:
        try:
            start, stop, count = (yaml.safe_load(v) for v in spec.split(":"))
        except yaml.YAMLError:
            raise SweepError(f"--grid {text!r}: START:STOP:N must be numbers") from None
        if not (all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (start, stop))
                and isinstance(count, int) and not isinstance(count, bool) and count >= 1
                and math.isfinite(start) and math.isfinite(stop)):
            raise SweepError(f"--grid {text!r}: START and STOP finite numbers, N an integer >= 1")
        values = tuple(round(float(v), 12) for v in np.linspace(start, stop, count))   # 0.18, not 0.18000000000000002
    else:
        try:
            values = tuple(yaml.safe_load(v) for v in spec.split(","))
        except yaml.YAMLError:
            raise SweepError(f"--grid {text!r}: a value is not YAML") from None
    if any(isinstance(v, float) for v in values):   # one column type: 1,2.5 -> 1.0, 2.5
        values = tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in values)
    if len(set(map(repr, values))) != len(values):
        raise SweepError(f"--grid {text!r}: a value repeats")
    return Axis(key, values)


def grid(axes: list[Axis]) -> list[dict]:
    """Every point of the product of the axes, as {key: value}, the last axis fastest."""
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise SweepError(f"an axis repeats: {keys}")
    return [dict(zip(keys, values)) for values in itertools.product(*(a.values for a in axes))]


def point_id(point: dict) -> str:
    """The key of a point in the table (its axis values, exactly)."""
    return json.dumps(point, sort_keys=True)


def flatten(metrics: dict, prefix: str = "") -> dict:
    """Nested metrics -> dotted keys, lists by index (`force.overshoot_N.0`)."""
    out = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, (list, tuple)):
            out.update({f"{name}.{i}": v for i, v in enumerate(value)})
        else:
            out[name] = value
    return out


def run_point(scenario: str, sets: dict, point: dict, controller: str, ik: str) -> dict:
    """One point, on a worker: its row (axis values, stable, status, wall_s, metrics)."""
    row = {**point, "point": point_id(point)}
    t0 = time.perf_counter()
    try:
        sc = load_scenario(scenario, {**sets, **point})
        row["stable"] = True
        if controller == "avic":
            try:
                check_gamma(sc, sc.avic["gamma"])
            except UnstableGammaError:
                row["stable"] = False
        metrics = run_metrics(run(sc, controller, ik, progress=False, check_stability=False))
        row.update({k: v for k, v in flatten(metrics).items()
                    if k not in ("scenario", "controller", "ik", "real_time_factor", "manipulability.unit")})
        row["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - the point fails, the sweep goes on; the row says why
        row["status"] = f"failed: {type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=3)
    row["wall_s"] = time.perf_counter() - t0
    return row


@dataclass(frozen=True)
class Sweep:
    scenario: str
    axes: tuple
    controller: str = "avic"
    ik: str = "dls"
    sets: dict | None = None

    def describe(self) -> dict:
        return {"scenario": self.scenario, "controller": self.controller, "ik": self.ik,
                "sets": self.sets or {}, "axes": {a.key: list(a.values) for a in self.axes}}


def check(sweep: Sweep, only_stable: bool) -> list[dict]:
    """Validate every point's scenario here (a bad value fails before any run); with
    only_stable, refuse a grid holding an unstable gamma. Returns the points."""
    points = grid(list(sweep.axes))
    unstable = []
    for point in points:
        try:
            sc = load_scenario(sweep.scenario, {**(sweep.sets or {}), **point})
        except ScenarioError as exc:
            raise SweepError(f"point {point_id(point)}: {exc}") from None
        if only_stable and sweep.controller == "avic":
            try:
                check_gamma(sc, sc.avic["gamma"])
            except UnstableGammaError:
                unstable.append(point_id(point))
    if unstable:
        raise SweepError(f"--only-stable: {len(unstable)} of {len(points)} points have an unstable gamma, "
                         f"e.g. {unstable[0]}")
    return points


def read_table(out: Path, sweep: Sweep) -> list[dict]:
    """The rows already in out/sweep.parquet (none if absent); refused if another sweep wrote it."""
    path = out / TABLE
    if not path.exists():
        return []
    table = pq.read_table(path)
    meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    mine = json.loads(json.dumps(sweep.describe()))
    if meta != mine:
        raise SweepError(f"{path} holds another sweep ({meta}); give another --out or remove it")
    return table.to_pylist()


WRITE_EVERY_S = 1.0
"""The table is rewritten at most this often while a sweep runs (a 1,000-row table takes ~20 ms),
and at its end or interruption."""


def write_table(out: Path, rows: list[dict], sweep: Sweep) -> None:
    """out/sweep.parquet and out/sweep.csv, each written to a temporary file and renamed."""
    table = pa.Table.from_pylist(sorted(rows, key=lambda r: r["point"]))
    table = table.replace_schema_metadata({META_KEY: json.dumps(sweep.describe()).encode()})
    for name, write in ((TABLE, pq.write_table), (CSV, pa_csv.write_csv)):
        tmp = out / f".{name}.tmp"
        write(table.drop_columns([c for c in ("traceback",) if c in table.column_names]) if name == CSV else table,
              tmp)
        os.replace(tmp, out / name)


def execute(sweep: Sweep, out: Path, *, scheduler: str | None = None, workers: int | None = None,
            only_stable: bool = False, progress: bool | None = None) -> list[dict]:
    """Run the points not yet in out's table; return every row (old and new)."""
    out.mkdir(parents=True, exist_ok=True)
    points = check(sweep, only_stable)
    rows = read_table(out, sweep)
    done = {r["point"] for r in rows}
    todo = [p for p in points if point_id(p) not in done]
    if not todo:
        return rows
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
        else:
            cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address="127.0.0.1:0")
            client = Client(cluster)
        with client:
            futures = [client.submit(run_point, sweep.scenario, sweep.sets or {}, p, sweep.controller, sweep.ik,
                                     pure=False) for p in todo]
            written = len(rows)
            try:
                with tqdm(total=len(points), initial=len(points) - len(todo), unit="point", desc="sweep",
                          disable=(progress is False) or None) as bar:
                    last = time.monotonic()
                    for future in as_completed(futures):
                        rows.append(future.result())
                        bar.update(1)
                        if time.monotonic() - last >= WRITE_EVERY_S:
                            write_table(out, rows, sweep)
                            written, last = len(rows), time.monotonic()
            finally:   # at the end, and on an interrupt: what was run is kept
                if len(rows) > written:
                    write_table(out, rows, sweep)
    finally:
        if cluster is not None:
            cluster.close()
    return rows
