"""avic sweep: the grid, the table (local cluster and a real scheduler with two workers give the
same rows, point for point), resuming, unstable points marked or refused, the CLI."""
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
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

def test_a_sweep_says_where_its_cluster_and_dashboard_are(tmp_path, monkeypatch, capsys):
    """The local cluster's address and dashboard link on stderr before the first point, both on
    127.0.0.1; the dashboard answers (bokeh: it was a "Dask needs bokeh" page)."""
    import avic_sim.sweep as sweep_module

    real, answers = sweep_module.as_completed, []
    expected = r"sweep: local Dask cluster tcp://127\.0\.0\.1:\d+, dashboard (http://127\.0\.0\.1:\d+/status)"

    def after_the_line(futures):
        line = capsys.readouterr().err.strip()
        found = re.fullmatch(expected, line)
        assert found, f"not the cluster's address and dashboard link: {line!r}"
        with urllib.request.urlopen(found.group(1), timeout=30) as page:
            answers.append((page.status, b"Dask needs bokeh" in page.read()))
        yield from real(futures)

    monkeypatch.setattr(sweep_module, "as_completed", after_the_line)
    execute(Sweep("flat", (parse_axis("gamma=0.05"),), sets={"duration_s": 0.2}), tmp_path, workers=1,
            progress=False)
    assert answers == [(200, False)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_real_scheduler_and_two_workers_give_the_local_table(local, tmp_path, capsys):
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
        capsys.readouterr()
        execute(sweep, tmp_path, scheduler=address, progress=False)
        assert capsys.readouterr().err.startswith(f"sweep: Dask scheduler {address}, dashboard ")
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


# --- bad input and run-time failures: one line, no traceback ------------------------------------

def test_grid_values_are_numbers_as_typed_and_a_lone_colon_is_refused():
    """YAML 1.1 read `1e-2` as a string and `4:20` as 260 (base 60)."""
    assert parse_axis("gamma=1e-2,2e-2") == Axis("avic.gamma", (0.01, 0.02))
    assert parse_axis("gamma=1e-2:3e-2:3") == Axis("avic.gamma", (0.01, 0.02, 0.03))
    assert parse_axis("B=.5,-3,inf") == Axis("avic.B", (0.5, -3.0, float("inf")))
    for text, message in (("B=4:20", "--grid 'B=4:20': '4:20' is no range (START:STOP:N) and no list of values "
                                     "(V1,V2,...)"),
                          ("B=1:2:3:4", "--grid 'B=1:2:3:4': '1:2:3:4' is no range (START:STOP:N) and no list of "
                                        "values (V1,V2,...)"),
                          ("gamma=1e-2:nan:3", "--grid 'gamma=1e-2:nan:3': START and STOP finite numbers, N an "
                                               "integer >= 1")):
        with pytest.raises(SweepError) as err:
            parse_axis(text)
        assert str(err.value) == message


def _cli(*args, timeout=120):
    """`avic sweep flat ARGS` in its own process: (exit code, stderr, wall seconds)."""
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "avic_sim.cli", "sweep", "flat", *args], capture_output=True,
                          text=True, timeout=timeout)
    return proc.returncode, proc.stderr, time.monotonic() - t0


@pytest.mark.parametrize("args, message", [
    (["--workers", "-1"], "--workers -1: expected the number of local workers, >= 1 (0: one per core)"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"],
     "--workers 2: sizes the local cluster; the workers of --scheduler tcp://127.0.0.1:8786 are its own"),
    (["--scheduler", "http://127.0.0.1:8786"],
     "--scheduler http://127.0.0.1:8786: expected tcp://HOST:PORT, a Dask scheduler's address (not http://)"),
    (["--scheduler", "ucx://127.0.0.1:8786"],
     "--scheduler ucx://127.0.0.1:8786: expected tcp://HOST:PORT, a Dask scheduler's address (not ucx://)"),
    (["--scheduler", "127.0.0.1:8786"],
     "--scheduler 127.0.0.1:8786: expected tcp://HOST:PORT, a Dask scheduler's address (no scheme)"),
    (["--scheduler", "tcp://127.0.0.1:99999"],
     "--scheduler tcp://127.0.0.1:99999: expected tcp://HOST:PORT, a Dask scheduler's address (PORT 1..65535)"),
    (["--scheduler", "tcp://127.0.0.1"], "--scheduler tcp://127.0.0.1: expected tcp://HOST:PORT, a Dask scheduler's "
                                         "address"),
], ids=["workers-negative", "workers-and-scheduler", "http", "ucx", "no-scheme", "port", "no-port"])
def test_bad_workers_or_scheduler_exit_2_with_one_line_before_anything(tmp_path, args, message):
    """--workers -1 hung (LocalCluster of -1 workers); another scheme gave distributed's error."""
    out = tmp_path / "out"
    code, err, _ = _cli("--grid", "gamma=0.05", "--out", str(out), *args, timeout=60)
    assert (code, err) == (2, f"avic sweep: error: {message}\n")
    assert not out.exists()     # refused before the output directory was made


class _Listener:
    """A TCP port on 127.0.0.1 that accepts and then says nothing, or `reply` (after reading
    what came), and keeps each connection open."""

    def __init__(self, reply: bytes | None = None):
        self.server = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.server.getsockname()[1]}"
        self.reply, self.accepted = reply, []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:   # closed
                return
            self.accepted.append(conn)
            if self.reply is not None:
                conn.settimeout(5.0)
                try:
                    conn.recv(65536)
                    conn.sendall(self.reply)
                except OSError:
                    pass

    def close(self):
        self.server.close()
        for conn in self.accepted:
            conn.close()


HTTP_REPLY = (b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain\r\nContent-Length: 11\r\n\r\nBad Request")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("reply, message", [
    (None, "no answer in the Dask protocol within 10 s (is it a Dask scheduler's port?)"),
    (HTTP_REPLY, "it answered, but not in the Dask protocol (an HTTP or another server?)"),
], ids=["silent", "http"])
def test_a_scheduler_that_does_not_speak_dask_fails_within_15_s(tmp_path, reply, message):
    """A port that accepted and stayed silent hung the sweep (no output for 600 s): distributed
    bounds the connect, not the handshake. An HTTP server's answer read as a frame length gave
    'Unable to allocate 3.01 EiB' in a traceback."""
    listener = _Listener(reply)
    try:
        code, err, wall_s = _cli("--grid", "gamma=0.05", "--set", "duration_s=0.2", "--out", str(tmp_path),
                                 "--scheduler", listener.address, timeout=90)
        assert listener.accepted, "the sweep never connected"
    finally:
        listener.close()
    assert (code, err) == (2, f"avic sweep: error: --scheduler {listener.address}: {message}\n")
    assert wall_s < 20.0, wall_s     # SCHEDULER_TIMEOUT_S (10 s) and the start-up of the command


def test_out_a_file_or_an_unwritable_path_exits_2_before_any_run(tmp_path, capsys):
    from avic_sim import cli

    (tmp_path / "file").write_text("")
    cases = [(tmp_path / "file", "exists and is not a directory"), (tmp_path / "file" / "sub", "Not a directory")]
    if os.geteuid() == 0:     # root writes anywhere but in a virtual file system
        cases.append((Path("/sys/avic-test/out"), "Operation not permitted"))
    else:
        cases.append((Path("/sys/avic-test/out"), "Permission denied"))
    for out, reason in cases:
        assert cli.main(["sweep", "flat", "--grid", "gamma=0.05", "--out", str(out)]) == 2
        captured = capsys.readouterr()
        what = reason if reason.startswith("exists") else f"cannot write there: {reason}"
        assert (captured.out, captured.err) == ("", f"avic sweep: error: --out {out}: {what}\n")


def test_a_full_disk_stops_the_sweep_keeping_the_rows_written(tmp_path, monkeypatch, capsys):
    """The table's writer raises ENOSPC from its third write on (as pyarrow does on a full disk):
    the table keeps the two points of the last good write, the sweep ends with one line, exit 1;
    a rerun with room runs the rest. A full disk at the figures: one line, exit 1, the table whole."""
    import errno

    from avic_sim import cli
    import avic_sim.sweep as sweep_module

    real, writes = pq.write_table, []

    def fills_up(table, where, **kw):
        writes.append(where)
        if len(writes) > 2:
            raise OSError(errno.ENOSPC, "Error writing bytes to file. Detail: [errno 28] No space left on device")
        return real(table, where, **kw)

    monkeypatch.setattr(sweep_module, "WRITE_EVERY_S", 0.0)   # a write after each point
    monkeypatch.setattr(sweep_module.pq, "write_table", fills_up)
    argv = ["sweep", "flat", "--grid", "gamma=0.05,0.06,0.07,0.08", "--set", "duration_s=0.2", "--workers", "1",
            "--out", str(tmp_path)]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.splitlines()   # what it does, its progress, then the one error line
    assert err[0] == "sweep: starting a local Dask cluster of 1 worker process for 4 points"
    assert [line for line in err if line.startswith("sweep: local Dask cluster ")], err
    assert [line for line in err if line.startswith("sweep: 0 / 4 points (0 %), ")], err
    error = err[-1]
    assert error == (f"avic sweep: error: {tmp_path / 'sweep.parquet'}: No space left on device: the sweep "
                     "stopped; the table keeps 2 of its 4 points (a rerun runs the other 2)"), error
    assert len(_rows(tmp_path / "sweep.parquet")) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.csv", "sweep.parquet"]   # no temporary file left

    monkeypatch.setattr(sweep_module.pq, "write_table", real)
    assert cli.main(argv) == 0
    capsys.readouterr()
    assert len(_rows(tmp_path / "sweep.parquet")) == 4

    def full(*_, **__):
        raise OSError(errno.ENOSPC, "No space left on device")

    from matplotlib.figure import Figure
    monkeypatch.setattr(Figure, "savefig", full)
    assert cli.main(argv) == 1        # all 4 points in the table: no run, the figures only
    drawing, *still, error = capsys.readouterr().err.splitlines()   # still: a line every 3 s if it is slow
    assert drawing == f"avic sweep: drawing the figures into {tmp_path}"
    assert all(line.startswith(f"{drawing}, ") for line in still), still
    assert error == f"avic sweep: error: {tmp_path}: No space left on device: no figures; the table holds all 4 points"


def test_the_help_says_how_often_the_table_is_rewritten(capsys):
    """It said "after each point"; the table is rewritten as points finish, every WRITE_EVERY_S at most."""
    import avic_sim.sweep as sweep_module
    from avic_sim import cli

    assert sweep_module.WRITE_EVERY_S == 1.0
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    assert "rewritten as points finish, at most once a second, and at the end" in " ".join(
        capsys.readouterr().out.split())
