"""avic sweep: the grid, the table (local cluster and a real scheduler with two workers give the
same rows, point for point), resuming, unstable points marked or refused, the CLI."""
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from avic_control.scenario import load_scenario
from avic_sim.simulator import run, run_metrics
from avic_sim.sweep import Axis, Sweep, SweepError, execute, grid, parse_axis, point_id

SHORT = {"duration_s": 1.0}
DASK = Path(sys.executable).with_name("dask")


def test_axes_parse_ranges_and_lists_with_aliases():
    assert parse_axis("gamma=0.01:0.2:3") == Axis("avic.gamma", (0.01, 0.105, 0.2))
    assert parse_axis("B=100,200,300") == Axis("avic.B", (100, 200, 300))
    assert parse_axis("stiffness.transition_s=0,0.5") == Axis("stiffness.transition_s", (0.0, 0.5))
    assert parse_axis("surface.profile=flat,burr").values == ("flat", "burr")
    for bad in ("gamma", "gamma=", "gamma=0:1:0", "gamma=0:1:2.5", "gamma=a:1:3", "gamma=1,1"):
        with pytest.raises(SweepError):
            parse_axis(bad)
    points = grid([parse_axis("gamma=0.05,0.1"), parse_axis("B=100,200")])
    assert points == [{"avic.gamma": 0.05, "avic.B": 100}, {"avic.gamma": 0.05, "avic.B": 200},
                      {"avic.gamma": 0.1, "avic.B": 100}, {"avic.gamma": 0.1, "avic.B": 200}]
    with pytest.raises(SweepError, match="repeats"):
        grid([parse_axis("gamma=0.05"), parse_axis("avic.gamma=0.1")])


def _rows(path):
    return {r["point"]: {k: v for k, v in r.items() if k != "wall_s"} for r in pq.read_table(path).to_pylist()}


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """gamma 0.05 (stable) and 0.3 (above the loop's 0.187 limit) on the local cluster."""
    out = tmp_path_factory.mktemp("local")
    sweep = Sweep("flat", (parse_axis("gamma=0.05,0.3"),), sets=SHORT)
    execute(sweep, out, workers=2, progress=False)
    return sweep, out


def test_each_row_is_the_batch_run_and_an_unstable_gamma_is_run_and_marked(local):
    sweep, out = local
    rows = _rows(out / "sweep.parquet")
    stable, unstable = rows[point_id({"avic.gamma": 0.05})], rows[point_id({"avic.gamma": 0.3})]
    direct = run_metrics(run(load_scenario("flat", {**SHORT, "avic.gamma": 0.05}), progress=False))
    assert stable["force.rms_error_N"] == direct["force"]["rms_error_N"]
    assert stable["manipulability.mean"] == direct["manipulability"]["mean"]
    assert (stable["stable"], stable["status"]) == (True, "ok")
    assert (unstable["stable"], unstable["status"]) == (False, "ok")
    assert unstable["force.rms_error_N"] > 10 * stable["force.rms_error_N"]
    assert (out / "sweep.csv").read_text().count("\n") == 3   # header + 2 points


def test_a_second_run_resumes_and_another_sweep_is_refused(local, tmp_path):
    sweep, out = local
    before = (out / "sweep.parquet").stat().st_mtime_ns
    t0 = time.monotonic()
    execute(sweep, out, progress=False)                    # all done: no cluster, no run
    assert time.monotonic() - t0 < 5.0 and (out / "sweep.parquet").stat().st_mtime_ns == before
    # interrupted after one point: the other is run, the first kept as it was
    rows = pq.read_table(out / "sweep.parquet").to_pylist()
    from avic_sim.sweep import write_table
    write_table(tmp_path, rows[:1], sweep)
    execute(sweep, tmp_path, workers=1, progress=False)
    assert _rows(tmp_path / "sweep.parquet") == _rows(out / "sweep.parquet")
    with pytest.raises(SweepError, match="holds another sweep"):
        execute(Sweep("flat", (parse_axis("gamma=0.05,0.1"),), sets=SHORT), out, progress=False)
    with pytest.raises(SweepError, match="--only-stable: 1 of 2 points have an unstable gamma"):
        execute(sweep, tmp_path / "strict", only_stable=True, progress=False)



def test_an_interrupted_sweep_keeps_the_points_it_ran(tmp_path, monkeypatch):
    """Ctrl-C after two of three points (within WRITE_EVERY_S of the start, so no timed write
    came): the two are in the table, and the rerun runs only the third."""
    import avic_sim.sweep as sweep_module

    real = sweep_module.as_completed

    def interrupted(futures):
        for n, future in enumerate(real(futures)):
            if n == 2:
                raise KeyboardInterrupt
            yield future

    sweep = Sweep("flat", (parse_axis("gamma=0.05,0.06,0.07"),), sets={"duration_s": 0.2})
    monkeypatch.setattr(sweep_module, "WRITE_EVERY_S", 1e9)
    monkeypatch.setattr(sweep_module, "as_completed", interrupted)
    with pytest.raises(KeyboardInterrupt):
        execute(sweep, tmp_path, workers=1, progress=False)
    assert len(_rows(tmp_path / "sweep.parquet")) == 2
    monkeypatch.setattr(sweep_module, "as_completed", real)
    rows = execute(sweep, tmp_path, workers=1, progress=False)
    assert len(rows) == 3 and len(_rows(tmp_path / "sweep.parquet")) == 3

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_real_scheduler_and_two_workers_give_the_local_table(local, tmp_path):
    sweep, out = local
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard", "--dashboard-address", "127.0.0.1:0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs += [subprocess.Popen([str(DASK), "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                                    "--nworkers", "1", "--no-dashboard",
                                    "--dashboard-address", "127.0.0.1:0"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
        from dask.distributed import Client
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(2, timeout=60)
                break
            except OSError:
                assert time.monotonic() < deadline, "the dask scheduler did not come up"
                time.sleep(0.5)
        execute(sweep, tmp_path, scheduler=address, progress=False)
        assert _rows(tmp_path / "sweep.parquet") == _rows(out / "sweep.parquet")
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)


def test_the_cli_writes_the_table_and_a_figure(tmp_path):
    cmd = [sys.executable, "-m", "avic_sim.cli", "sweep", "flat", "--grid", "transition_s=0,0.5", "--set",
           "duration_s=4.5", "--workers", "1", "--out", str(tmp_path), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert (summary["points"], summary["failed"], summary["unstable"]) == (2, 0, 0)
    assert summary["figures"] == [str(tmp_path / "sweep.png")] and (tmp_path / "sweep.png").stat().st_size > 10_000
    rows = _rows(tmp_path / "sweep.parquet")
    assert rows[point_id({"stiffness.transition_s": 0.5})]["force.overshoot_N.0"] == pytest.approx(0.1860, abs=0.002)
    bad = subprocess.run(cmd[:-3] + ["--grid", "gamma=x:1:2", "--out", str(tmp_path / "bad")], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "avic sweep: error: --grid" in bad.stderr
