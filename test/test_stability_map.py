"""avic stability --map: each run classed by its measured outcome, with the paper's bound and the
loop's linear limit per B beside it."""
import json
import subprocess
import sys

import pytest

from avic_sim.stability_map import LOST, RINGING, SETTLED, bounds, outcome, stability_map


def test_a_row_is_classed_by_contact_loss_then_ringing():
    row = {"status": "ok", "contact_lost_fraction": 0.0, "force.rms_error_N": 0.03}
    assert outcome(row) == SETTLED
    assert outcome({**row, "force.rms_error_N": 2.5}) == RINGING
    assert outcome({**row, "contact_lost_fraction": 0.02, "force.rms_error_N": 2.5}) == LOST
    assert outcome({"status": "failed: ValueError: x"}) is None


def test_the_bounds_per_b_are_eq_51_and_the_loops_limit():
    b = bounds("flat", {}, 260.0)
    assert b["paper_eq51"] == pytest.approx(260 * 0.001 / (260 * 0.001 + 1.0))   # 0.2063 (docs/paper.md)
    assert b["loop"] == pytest.approx(0.1874, abs=1e-4)                          # avic stability flat


def test_the_map_classes_each_run(tmp_path):
    result = stability_map("flat", (0.05, 0.3), (260.0,), tmp_path, {"duration_s": 1.5}, workers=1, progress=False)
    assert result["outcome"] == {(0.05, 260.0): SETTLED, (0.3, 260.0): LOST}
    assert (tmp_path / "sweep.parquet").exists()


def test_the_cli_draws_the_map(tmp_path):
    """The values as typed: 5e-2 and 2.6e2 are numbers (YAML 1.1 read both as strings)."""
    proc = subprocess.run([sys.executable, "-m", "avic_sim.cli", "stability", "flat", "--map", "--map-gamma", "5e-2",
                           "--map-b", "2.6e2", "--set", "duration_s=1.5", "--workers", "1", "--out", str(tmp_path),
                           "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["outcome"] == [{"gamma": 0.05, "B": 260, "outcome": SETTLED}]
    assert (tmp_path / "stability_map.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (["--workers", "-1"], "--workers -1: expected the number of local workers, >= 1 (0: one per core)"),
    (["--map-b", "4:20"], "--map-b '4:20': '4:20' is no range (START:STOP:N) and no list of values (V1,V2,...)"),
    (["--map-gamma", "1e-2:nan:3"], "--map-gamma '1e-2:nan:3': START and STOP finite numbers, N an integer >= 1"),
], ids=["workers", "base-60", "nan"])
def test_bad_map_arguments_exit_2_with_one_line(tmp_path, args, message):
    """--workers -1 hung; YAML 1.1 read --map-b 4:20 as 260 (base 60) and ran it."""
    out = tmp_path / "map"
    proc = subprocess.run([sys.executable, "-m", "avic_sim.cli", "stability", "flat", "--map", "--map-gamma", "0.05",
                           "--map-b", "260", "--set", "duration_s=0.2", "--out", str(out), *args],
                          capture_output=True, text=True, timeout=60)
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", f"avic stability: error: {message}\n")
    assert not out.exists()

