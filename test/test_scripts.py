"""scripts/run_sim.sh end to end: the README's main job, its --json contract and Ctrl-C."""
import json
import math
import os
import re
import signal
import time

import pytest

from ros_processes import REPO_ROOT

SCRIPT = str(REPO_ROOT / "scripts" / "run_sim.sh")
HW_SCRIPT = str(REPO_ROOT / "scripts" / "run_hw.sh")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purpose
        return f.read().split(") ")[1][0] != "Z"


def test_run_sim_json_is_the_batch_metrics(ros_processes, tmp_path):
    from avic_sim.scenario import load_scenario
    from avic_sim.simulator import run, run_metrics

    out = tmp_path / "run"
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "crack", "--controller", "classical", "--duration",
                                             "0.5", "--json", "--out", str(out)])
    assert script.wait(180) == 0, script.stderr()[-3000:]
    metrics = json.loads(script.stdout())  # stdout holds only the JSON (logs on stderr)
    batch = json.loads(json.dumps(run_metrics(run(load_scenario("crack"), "classical", "dls", duration=0.5,
                                                  progress=False))))
    metrics.pop("real_time_factor"), batch.pop("real_time_factor")
    assert metrics.pop("recording")["complete"]  # avic analyze: every step of the run is in the file
    assert metrics.keys() == batch.keys() and metrics["controller"] == "classical"
    assert math.isclose(metrics["force"]["rms_error_N"], batch["force"]["rms_error_N"], rel_tol=1e-9)
    assert math.isclose(metrics["manipulability"]["mean"], batch["manipulability"]["mean"], rel_tol=1e-9)
    assert (out / "run.mcap").is_file()
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", script.stderr())]
    assert len(pids) == 5 and not any(map(_alive, pids))


def test_ctrl_c_stops_every_process_the_script_started(ros_processes, tmp_path):
    script = ros_processes.start("run_sim", ["bash", SCRIPT, "flat", "--out", str(tmp_path / "run")])
    script.wait_for_output(r"started plant_sim \(pid \d+\)", 60.0, stream="stderr")
    time.sleep(2.0)  # running
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", script.stderr())]
    assert len(pids) == 5 and all(map(_alive, pids))
    script.signal(signal.SIGINT)
    assert script.wait(30) == 130, script.stderr()[-2000:]
    assert not any(map(_alive, pids)), [p for p in pids if _alive(p)]


def test_bad_arguments_exit_2_with_the_reason():
    import subprocess

    for args, reason in ((["--duration", "abc"], "--duration must be a number"),
                         (["--controller", "pid"], "--controller avic|classical"),
                         (["--bogus"], "unknown option --bogus")):
        done = subprocess.run(["bash", SCRIPT, "flat", *args], capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and reason in done.stderr, (args, done.stderr)


@pytest.mark.parametrize("script", [[SCRIPT], [HW_SCRIPT, "--emulate"]], ids=["run_sim", "run_hw"])
@pytest.mark.parametrize("duration, reason", [
    ("1e9", "--duration: 1e+09 s is past flat's longest meaningful run, 14.375 s (where its path leaves the "
            "arm's reach, 0.574 m)"),
    ("14.4", "--duration: 14.4 s is past flat's longest meaningful run, 14.375 s"),
    ("inf", "--duration: must be a finite number of seconds > 0 (0: the scenario's duration_s, 10 s), got inf"),
    ("nan", "got nan"),
    ("-1", "got -1.0"),
])
def test_a_duration_past_the_path_or_not_finite_exits_2_before_starting_anything(script, duration, reason):
    import subprocess

    done = subprocess.run(["bash", script[0], "flat", "--duration", duration, *script[1:]], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and reason in done.stderr, done.stderr
    assert "graph:" not in done.stderr  # refused before the ROS environment and any process


def test_duration_zero_is_the_scenario_duration_in_the_scripts():
    """run_sim.sh and run_hw.sh pass avic_duration's value as every node's stop_after_s."""
    import subprocess

    done = subprocess.run(["bash", "-c", f"source {REPO_ROOT}/scripts/graph.sh && avic_duration flat 0 "
                           "&& avic_duration slope 0 && avic_duration flat 14.375 && avic_duration flat 1"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["10.000000000", "10.000000000", "14.375000000", "1.000000000"]
