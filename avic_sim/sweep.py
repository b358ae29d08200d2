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
completed in any order for the progress bar. A sweep that runs points first says on stderr which
scheduler runs them and where its dashboard is (announce).

Bad input (a grid, --workers, --scheduler, --out) is refused before any run (SweepError). A
--scheduler must answer Dask's identity request as a scheduler within SCHEDULER_TIMEOUT_S:
distributed bounds the TCP connect but not the handshake after it, so a port that accepts and
stays silent would hang a Client forever. A table that cannot be written (a full disk) stops the
sweep (SweepFailure) with the table as it was last written. The local cluster logs nothing: a
point's failure is in its row, the cluster's own in an exception here, and what it logs as a
stopped sweep closes it (the workers it kills, their heartbeats to the closed scheduler) is not
the user's to act on.
"""
from __future__ import annotations

import asyncio
import itertools
import json
import logging
import math
import os
import socket
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
from dask.distributed import Client, LocalCluster, as_completed
from distributed.comm import connect
from distributed.core import send_recv

from avic_control import yaml_loader
from avic_control.scenario import ScenarioError, load_scenario
from avic_control.stability import UnstableGammaError, check_gamma
from avic_ros.progress import Progress, phase
from avic_sim.simulator import run, run_metrics

ALIASES = {"gamma": "avic.gamma", "B": "avic.B", "M": "avic.M", "transition_s": "stiffness.transition_s"}
"""Short axis names for the parameters swept most (any dotted scenario key works too)."""
TABLE, CSV, META_KEY = "sweep.parquet", "sweep.csv", b"avic_sweep"


SCHEDULER_TIMEOUT_S = 10.0
"""The longest a --scheduler gets to connect and answer Dask's identity request (a scheduler on
a loaded machine answers in milliseconds)."""


class SweepError(ValueError):
    """A grid, a resume, an output directory or a scheduler that cannot be used: a usage error
    (exit code 2), raised before any run."""


class SweepFailure(RuntimeError):
    """The sweep stopped while it ran (its table could not be written); the message names the
    file and the points the table keeps (exit code 1)."""


@dataclass(frozen=True)
class Axis:
    key: str          # dotted scenario key
    values: tuple


def parse_axis(text: str) -> Axis:
    """`KEY=START:STOP:N` or `KEY=V1,V2,...` (parse_values), KEY a dotted scenario key or an ALIASES name."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or not name or not spec.strip():
        raise SweepError(f"--grid {text!r}: expected KEY=START:STOP:N or KEY=V1,V2,...")
    return Axis(ALIASES.get(name, name), parse_values(spec, f"--grid {text!r}"))


def parse_values(spec: str, what: str) -> tuple:
    """`START:STOP:N` (N values, both ends included) or `V1,V2,...`, each value read by
    yaml_loader (YAML 1.2 scalars: 1e-2 a number); any other use of `:` is refused. `what`
    (e.g. `--grid 'gamma=...'`) starts each SweepError's message."""
    def value(item: str):
        try:
            return yaml_loader.load(item, what)
        except yaml_loader.YamlError as exc:
            raise SweepError(f"{what}: {item.strip()!r} is not a value: {exc.problem}") from None

    if not spec.strip():
        raise SweepError(f"{what}: expected START:STOP:N or V1,V2,...")
    if spec.count(":") == 2:
        start, stop, count = (value(v) for v in spec.split(":"))
        if not (all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (start, stop))
                and isinstance(count, int) and not isinstance(count, bool) and count >= 1
                and math.isfinite(start) and math.isfinite(stop)):
            raise SweepError(f"{what}: START and STOP finite numbers, N an integer >= 1")
        values = tuple(round(float(v), 12) for v in np.linspace(start, stop, count))   # 0.18, not 0.18000000000000002
    elif ":" in spec:
        raise SweepError(f"{what}: {spec.strip()!r} is no range (START:STOP:N) and no list of values (V1,V2,...)")
    else:
        values = tuple(value(v) for v in spec.split(","))
    if any(isinstance(v, float) for v in values):   # one column type: 1,2.5 -> 1.0, 2.5
        values = tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in values)
    if len(set(map(repr, values))) != len(values):
        raise SweepError(f"{what}: a value repeats")
    return values


def check_workers(workers: int | None, scheduler: str | None) -> int:
    """The local cluster's size: `workers` >= 1, or one per core for None or 0; SweepError for
    a negative count, or a count beside a --scheduler (whose workers are its own)."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise SweepError(f"--workers {workers}: expected the number of local workers, >= 1 (0: one per core)")
    if workers and scheduler:
        raise SweepError(f"--workers {workers}: sizes the local cluster; the workers of --scheduler {scheduler} "
                         "are its own")
    return workers or os.cpu_count() or 1


def check_scheduler(address: str) -> str:
    """`tcp://HOST:PORT`, HOST an IP address or a name that resolves, PORT 1..65535; SweepError
    naming what is wrong otherwise."""
    parts = urlsplit(address)
    usage = f"--scheduler {address}: expected tcp://HOST:PORT, a Dask scheduler's address"
    if parts.scheme != "tcp" or not parts.netloc:
        raise SweepError(f"{usage} ({f'not {parts.scheme}://' if parts.scheme else 'no scheme'})")
    try:
        port = parts.port
    except ValueError:
        port = 0
    if port == 0:
        raise SweepError(f"{usage} (PORT 1..65535)")
    if not parts.hostname or port is None or parts.path or parts.query or parts.fragment or parts.username:
        raise SweepError(usage)
    try:
        socket.getaddrinfo(parts.hostname, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise SweepError(f"--scheduler {address}: cannot resolve {parts.hostname}: "
                         f"{getattr(exc, 'strerror', None) or exc}") from None
    return address


async def _identity(address: str, timeout_s: float) -> dict:
    comm = await connect(address, timeout=timeout_s)
    try:
        return await send_recv(comm, op="identity")
    finally:
        comm.abort()


def connect_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> Client:
    """A Client of the Dask scheduler at `address` (check_scheduler), once it has answered Dask's
    identity request as a scheduler; SweepError naming the address if nothing accepts there,
    the peer does not speak the Dask protocol (silent, HTTP, ...) or is no scheduler, within
    timeout_s in all."""
    start = time.monotonic()
    try:
        identity = asyncio.run(asyncio.wait_for(_identity(address, timeout_s), timeout_s))
    except asyncio.TimeoutError:
        raise SweepError(f"--scheduler {address}: no answer in the Dask protocol within {timeout_s:g} s (is it a "
                         "Dask scheduler's port?)") from None
    except OSError as exc:   # refused until the time-out, or closed by the peer (CommClosedError)
        raise SweepError(f"--scheduler {address}: cannot connect: {' '.join(str(exc).split())}") from None
    except Exception:  # noqa: BLE001 - what a peer that is not Dask sends fails to decode, in any way
        raise SweepError(f"--scheduler {address}: it answered, but not in the Dask protocol (an HTTP or another "
                         "server?)") from None
    kind = identity.get("type") if isinstance(identity, dict) else None
    if kind != "Scheduler":
        raise SweepError(f"--scheduler {address}: a Dask {kind or 'peer'} answered, not a scheduler")
    left = max(1.0, timeout_s - (time.monotonic() - start))
    try:
        return Client(address, timeout=f"{left}s")
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--scheduler {address}: cannot connect: {exc}") from None


def announce(client: Client, local: bool) -> str:
    """The line a sweep prints on stderr before its first point: the scheduler's address (the local
    cluster's or --scheduler's) and its dashboard's link, or that it serves none."""
    try:
        dashboard = client.dashboard_link or "none"
    except KeyError:   # a scheduler started without one (Client.dashboard_link has no default for it)
        dashboard = "none"
    where = "local Dask cluster" if local else "Dask scheduler"
    return f"sweep: {where} {client.scheduler.address}, dashboard {dashboard}"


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
    """out/sweep.parquet and out/sweep.csv, both written to temporary files, then renamed. If a
    write fails (OSError, e.g. a full disk) neither file is replaced, the temporary ones are
    removed and the OSError names the file (its `filename`)."""
    table = pa.Table.from_pylist(sorted(rows, key=lambda r: r["point"]))
    table = table.replace_schema_metadata({META_KEY: json.dumps(sweep.describe()).encode()})
    csv = table.drop_columns([c for c in ("traceback",) if c in table.column_names])
    files = [(out / f".{name}.tmp", out / name, write, data)
             for name, write, data in ((TABLE, pq.write_table, table), (CSV, pa_csv.write_csv, csv))]
    try:
        for tmp, path, write, data in files:
            try:
                write(data, tmp)
            except OSError as exc:
                reason = os.strerror(exc.errno) if exc.errno else " ".join(str(exc).split())
                raise OSError(exc.errno, reason, str(path)) from exc
        for tmp, path, _, _ in files:
            os.replace(tmp, path)
    except OSError:
        for tmp, _, _, _ in files:
            tmp.unlink(missing_ok=True)
        raise


def prepare_out(out: Path) -> None:
    """Create the directory `out` and check that a file can be written in it; SweepError naming
    it otherwise (a file, a read-only or virtual file system, no permission)."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise SweepError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def _save(out: Path, rows: list[dict], sweep: Sweep, kept: int, total: int) -> int:
    """write_table; the rows it holds now, or SweepFailure naming the file and the `kept` rows of
    the table as last written."""
    try:
        write_table(out, rows, sweep)
    except OSError as exc:
        raise SweepFailure(f"{exc.filename}: {exc.strerror}: the sweep stopped; the table keeps {kept} of its "
                           f"{total} points (a rerun runs the other {total - kept})") from None
    return len(rows)


def execute(sweep: Sweep, out: Path, *, scheduler: str | None = None, workers: int | None = None,
            only_stable: bool = False, progress: bool | None = None) -> list[dict]:
    """Run the points not yet in out's table, saying first on stderr where (announce); return every
    row (old and new). SweepError for bad input (before any run), SweepFailure if the table cannot
    be written."""
    n_workers = check_workers(workers, scheduler)
    if scheduler:
        check_scheduler(scheduler)
    points = check(sweep, only_stable)
    prepare_out(out)
    rows = read_table(out, sweep)
    done = {r["point"] for r in rows}
    todo = [p for p in points if point_id(p) not in done]
    if not todo:
        return rows
    cluster = None
    try:
        if scheduler:
            client = connect_scheduler(scheduler)
        else:
            workers_text = f"{n_workers} worker process{'es' * (n_workers != 1)}"
            with phase("sweep", f"starting a local Dask cluster of {workers_text} for {len(todo)} points",
                       enabled=progress is not False):
                cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL)
            client = Client(cluster)
        with client:
            print(announce(client, local=cluster is not None), file=sys.stderr, flush=True)
            futures = [client.submit(run_point, sweep.scenario, sweep.sets or {}, p, sweep.controller, sweep.ik,
                                     pure=False) for p in todo]
            written, failed = len(rows), False
            try:
                with Progress("sweep", len(points), unit="points", enabled=progress is not False,
                              heartbeat=True) as bar:
                    bar.set(len(points) - len(todo))
                    last = time.monotonic()
                    for future in as_completed(futures):
                        rows.append(future.result())
                        bar.update(1)
                        if time.monotonic() - last >= WRITE_EVERY_S:
                            failed = True   # until _save returns: a write that failed is not tried again below
                            written, failed = _save(out, rows, sweep, written, len(points)), False
                            last = time.monotonic()
            finally:   # at the end, and on an interrupt: what was run is kept
                if len(rows) > written and not failed:
                    _save(out, rows, sweep, written, len(points))
    finally:
        if cluster is not None:
            with phase("sweep", "stopping the local Dask cluster", enabled=progress is not False):
                cluster.close()
    return rows
