"""avic_sim.cli: usage errors exit 2 with one line, durations are bounded, JSON is strict."""
import contextlib
import json

import pytest

from avic_sim import cli


def strict_loads(text):
    """json.loads that refuses NaN, Infinity and -Infinity (RFC 8259)."""
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


def usage_error(capsys, argv) -> str:
    """Run `avic argv`, which must exit 2 with one line on stderr and nothing on stdout."""
    assert cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, (out, err)
    return err


@pytest.mark.parametrize("duration, message", [
    ("1e9", "--duration: 1e+09 s is past flat's longest meaningful run, 14.375 s (where its path leaves "
            "the arm's reach, 0.574 m)"),
    ("30", "--duration: 30 s is past flat's longest meaningful run, 14.375 s"),
    ("inf", "--duration: must be a finite number of seconds > 0 (0: the scenario's duration_s, 10 s), got inf"),
    ("nan", "--duration: must be a finite number of seconds > 0 (0: the scenario's duration_s, 10 s), got nan"),
    ("-1", "got -1.0"),
])
def test_sim_refuses_a_duration_that_is_not_finite_or_past_the_path(capsys, duration, message):
    err = usage_error(capsys, ["sim", "flat", "--duration", duration])
    assert err.startswith("avic sim: error: ") and message in err, err


def test_sim_duration_zero_is_the_scenario_duration(capsys):
    assert cli.main(["sim", "flat", "--set", "duration_s=0.3", "--duration", "0", "--json"]) == 0
    assert strict_loads(capsys.readouterr().out)["duration_s"] == pytest.approx(0.3)


def test_sim_json_and_metrics_json_are_strict(capsys, tmp_path):
    # 0.2 s is inside the 0.5 s transient the RMS and contact metrics skip: they have no samples.
    assert cli.main(["sim", "flat", "--duration", "0.2", "--json", "--out", str(tmp_path)]) == 0
    printed = strict_loads(capsys.readouterr().out)
    written = strict_loads((tmp_path / "metrics.json").read_text())
    for m in (printed, written):
        assert m["force"]["rms_error_N"] is None and m["position"]["rms_error_m"] is None
        assert m["contact_lost_fraction"] is None
        assert m["force"]["max_N"] == pytest.approx(29.96, abs=0.01)
    printed.pop("real_time_factor"), written.pop("real_time_factor")
    assert printed == written



def test_rate_sets_the_control_period_of_sim_and_the_gamma_bounds_of_stability(capsys):
    assert cli.main(["sim", "flat", "--rate", "500", "--duration", "0.3", "--json"]) == 0
    m = strict_loads(capsys.readouterr().out)
    assert m["control_period_s"] == 0.002 and m["duration_s"] == pytest.approx(0.3)
    limits = {}
    for rate in ("1000", "500"):
        assert cli.main(["stability", "flat", "--rate", rate, "--json"]) == 0
        rep = strict_loads(capsys.readouterr().out)
        limits[rate] = (rep["xi_s"], round(rep["actual_limit"], 4), round(rep["paper_bound_eq51"][0], 4))
    assert limits == {"1000": (0.001, 0.1874, 0.2063), "500": (0.002, 0.5459, 0.3421)}
    err = usage_error(capsys, ["sim", "flat", "--rate", "300"])
    assert "rate 300 Hz: its period 3,333,333.333 ns is not a whole number of ns" in err, err
    err = usage_error(capsys, ["sim", "flat", "--rate", "250"])
    assert "sensor.cutoff_hz: must be below the Nyquist frequency 125 Hz" in err, err

@pytest.mark.parametrize("angles", [["nan", "0", "0"], ["inf", "0", "0"], ["--", "0", "-inf", "0"]])
def test_kinematics_refuses_non_finite_angles(capsys, angles):
    err = usage_error(capsys, ["kinematics", "fk", *angles])
    assert err.startswith("avic kinematics: error: joint angles must be finite numbers (rad), got "), err


def test_kinematics_of_table_1_row_1(capsys):
    assert cli.main(["kinematics", "fk", "--json", "--", "-0.85", "2.16", "0.39"]) == 0
    out = strict_loads(capsys.readouterr().out)
    assert (out["x_m"], out["y_m"]) == pytest.approx((0.160699, 0.180050), abs=1e-6)
    assert out["manipulability_cm2"] == pytest.approx(650.60, abs=0.01)


@pytest.mark.parametrize("argv, message", [
    (["sim", "flat", "--set", "force.desired_N"], "avic sim: error: --set 'force.desired_N': expected KEY=VALUE"),
    (["sim", "flat", "--set", "avic.B=[1,"], "avic sim: error: --set 'avic.B=[1,': the value is not YAML"),
    (["sim", "flat", "--set", 'force.desired_N="20"'], "force.desired_N: expected a number, got '20'"),
    (["kinematics", "fk", "0", "0"], "avic kinematics: error: the arm has 3 joints, got 2 angles"),
    (["stability", "flat", "--set", "ik.k1"], "avic stability: error: --set 'ik.k1': expected KEY=VALUE"),
])
def test_usage_errors_exit_2_with_one_line(capsys, argv, message):
    assert message in usage_error(capsys, argv)


@pytest.mark.parametrize("argv", [["sim"], ["stability"], ["compare"], ["sweep", "--grid", "gamma=0.1", "--out", "d"],
                                  ["kinematics", "fk", "0", "0", "0"]])
def test_every_subcommand_that_takes_a_scenario_defaults_to_flat(capsys, argv):
    """`avic sweep` once needed a scenario where compare and stability took flat."""
    assert cli.build_parser().parse_args(argv).scenario == "flat"
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args([*argv[:2 if argv[0] == "kinematics" else 1], "--help"])
    assert "(default: flat)" in " ".join(capsys.readouterr().out.split())


def test_set_numbers_are_read_as_typed_and_no_base_60(capsys):
    """YAML 1.1 read `2.6e2` as a string and `4:20` as 260 (base 60)."""
    assert cli.main(["stability", "flat", "--set", "avic.B=2.6e2", "--set", "avic.M=[.5, 1]", "--json"]) == 0
    rep = strict_loads(capsys.readouterr().out)
    assert (rep["B"], rep["M"]) == ([260.0, 260.0], [0.5, 1.0])
    err = usage_error(capsys, ["stability", "flat", "--set", "force.desired_N=4:20"])
    assert err.startswith("avic stability: error: ") and err.endswith(
        "flat.yaml: force.desired_N: expected a number, got '4:20'\n"), err


def test_a_scenario_file_with_a_key_twice_is_refused_naming_it(capsys, tmp_path):
    from avic_control.scenario import config_dir

    lines = (config_dir() / "scenarios" / "flat.yaml").read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  gamma:"))
    path = tmp_path / "twice.yaml"
    path.write_text("\n".join(lines[:at] + ["  gamma: [0.3, 0.3]"] + lines[at:]) + "\n")
    err = usage_error(capsys, ["sim", str(path), "--duration", "0.1"])
    assert err == f"avic sim: error: {path}, line {at + 2}: invalid YAML: duplicate key avic.gamma " \
                  f"(first at line {at + 1})\n", err


@pytest.mark.parametrize("argv", [["sim", "flat", "--duration", "0.5"], ["sim", "flat", "--duration", "0.5", "--json"],
                                  ["sim", "--list"], ["sim", "--help"]], ids=["text", "json", "list", "help"])
def test_a_reader_that_goes_away_ends_the_command_quietly(argv):
    """`avic sim flat | head -3` ended with a BrokenPipeError traceback. The pipe's reader is
    gone before the command writes (its end closed before the start): every write meets it."""
    import os
    import subprocess
    import sys

    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run([sys.executable, "-m", "avic_sim.cli", *argv], stdout=write, stderr=subprocess.PIPE,
                              text=True, timeout=300)
    finally:
        os.close(write)
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr
    # 141 as a shell gives a program SIGPIPE ended; argparse's help swallows the write's error itself
    assert cli.EXIT_PIPE_CLOSED == 141
    assert done.returncode == (0 if argv[-1] == "--help" else 141), done.stderr


def test_sim_says_its_progress_on_stderr_in_a_log_and_json_stays_clean(capsys):
    """Observed: `avic sim` drew its bar only on a terminal: in a log or CI it said nothing until the
    summary. With stderr not a terminal it writes plain lines (at most one a second, and its last
    one); --json keeps stdout the JSON alone."""
    assert cli.main(["sim", "flat", "--duration", "0.3"]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("flat | controller avic | ik dls | 0.300 s at 1 ms")
    last = err.splitlines()[-1]
    assert last.startswith("flat/avic/dls: simulated 0.300 / 0.300 s (100 %), ") and last.endswith("x real time"), err
    assert cli.main(["sim", "flat", "--duration", "0.3", "--json"]) == 0
    out, err = capsys.readouterr()
    assert strict_loads(out)["duration_s"] == pytest.approx(0.3) and err == ""


def test_tune_pid_says_its_iterations_on_stderr(capsys):
    """`avic tune-pid` ran its SQP for 15-30 s without a line; it says each second which iteration it is at."""
    from avic_control.scenario import config_dir
    from avic_control.timebase import period_ns_at
    from avic_control.yaml_loader import read
    from avic_sim.pid_tuning import tune_pid

    with contextlib.suppress(RuntimeError):   # one iteration may find no feasible gains: not the point here
        tune_pid(read(config_dir() / "robot.yaml"), period_ns_at(1000.0), maxiter=1, progress=True)
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "tune-pid: SLSQP iteration 0 of at most 1, 1 gain sets tried (0 s)"
    assert lines[-1].startswith("tune-pid: SLSQP iteration 1 of at most 1, "), lines
