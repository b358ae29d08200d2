"""scripts/run_sim.sh end to end: the README's main job, its --json contract and Ctrl-C."""
import json
import math
import os
import re
import signal
import time

from ros_processes import REPO_ROOT

SCRIPT = str(REPO_ROOT / "scripts" / "run_sim.sh")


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
