"""`--help` on every console script of setup.py: exit 0, the usage and, for a node, every
parameter it validates with (its param_specs()), before any ROS, bus or file work.

Each script's `main` runs in a process of its own (`python -c`, as the console script calls it)
in an empty working directory, on a domain nobody uses, with rclpy.init, rclpy's Context.init
and can.Bus replaced by a guard that ends the process with GUARD_EXIT: no participant can be
created, no CAN bus opened. The ROS log directory (written by rclpy.init) must not appear."""
from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

from avic_ros.env import free_domain_id, ros_environment

ROOT = Path(__file__).resolve().parents[1]
GUARD_EXIT = 97
HARNESS = f"""
import importlib, os, sys
import can, rclpy, rclpy.context

def guard(*args, **kwargs):
    sys.stderr.write("--help touched ROS or a CAN bus\\n")
    sys.stderr.flush()
    os._exit({GUARD_EXIT})

rclpy.init = rclpy.context.Context.init = can.Bus = guard
module, function = sys.argv[1].split(":")
main = getattr(importlib.import_module(module), function)
sys.argv = [sys.argv[2], sys.argv[3]]
sys.exit(main())
"""


def console_scripts() -> dict[str, str]:
    """name -> module:function, from setup.py's entry points."""
    text = (ROOT / "setup.py").read_text()
    block = text[text.index('"console_scripts"'):]
    block = block[:block.index("]")]
    return dict(re.findall(r'"(\w+) = ([\w.]+:\w+)"', block))


SCRIPTS = console_scripts()


def test_setup_py_lists_the_console_scripts():
    assert {"avic", "plant_sim", "ft_sensor_driver", "impedance_controller", "ik_resolver", "servo_bridge",
            "drive_emulator", "recorder", "live_view", "control_chain", "avic_lifecycle"} <= set(SCRIPTS)


def node_class(module_name: str):
    """The node class (an AvicNode with a NAME) a node module defines; None for other scripts."""
    from avic_ros.node import AvicNode

    module = importlib.import_module(module_name)
    found = [v for v in vars(module).values()
             if isinstance(v, type) and issubclass(v, AvicNode) and v.__module__ == module_name
             and getattr(v, "NAME", "")]
    assert len(found) <= 1, found
    return found[0] if found else None


def _flat(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("flag", ["--help", "-h"])
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_help_exits_0_with_the_usage_and_every_parameter_before_any_ros_bus_or_file_work(tmp_path, script, flag):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = ros_environment(free_domain_id())
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["PYTHONPATH"] = str(ROOT)
    done = subprocess.run([sys.executable, "-c", HARNESS, SCRIPTS[script], script, flag], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, (done.returncode, done.stderr[-3000:])
    assert list(cwd.iterdir()) == [] and not (tmp_path / "ros_log").exists()
    out = done.stdout
    module_name = SCRIPTS[script].split(":")[0]
    cls = node_class(module_name)
    if cls is not None:
        assert out.startswith(f"usage: ros2 run avic {script} [--ros-args -p NAME:=VALUE ... --params-file FILE]\n")
        about = importlib.import_module(module_name).__doc__.strip().split("\n\n")[0]
        assert _flat(about) in _flat(out)
        specs = cls.param_specs()
        listed = re.findall(r"^  (\w+): ", out, re.MULTILINE)
        assert listed == [spec.name for spec in specs]
        for spec in specs:   # the type, and the range where there is one, from the very spec
            line = next(line for line in out.splitlines() if line.startswith(f"  {spec.name}: "))
            assert line.startswith(f"  {spec.name}: {spec.ptype.name.lower()}, default "), line
            assert spec.constraints() == [] or ", ".join(spec.constraints()) in line, line
            assert line.endswith(", read-only") == spec.read_only, line
    elif script == "control_chain":
        from avic_bringup.control_chain import COMPONENTS

        assert out.startswith("usage: ros2 run avic control_chain --node NODE ")
        assert re.findall(r"^  (\w+) ", out, re.MULTILINE) == list(COMPONENTS)
    else:   # argparse's
        assert out.startswith(f"usage: {script} ")
        if script == "drive_emulator":
            from avic_hw_bridge.nodes.drive_emulator import build_parser

            options = [a.option_strings[-1] for a in build_parser()._actions if a.option_strings]
            assert options and all(option in out for option in options)


@pytest.mark.parametrize("node", ["ik_resolver", "servo_bridge"])
def test_a_composed_nodes_help_lists_its_parameters_and_builds_nothing(tmp_path, node):
    """`control_chain --node NODE --help`: NODE's parameters, exit 0, nothing built."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = ros_environment(free_domain_id())
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["PYTHONPATH"] = str(ROOT)
    harness = HARNESS.replace("sys.argv = [sys.argv[2], sys.argv[3]]", "sys.argv = sys.argv[2:]")
    done = subprocess.run([sys.executable, "-c", harness, SCRIPTS["control_chain"], "control_chain",
                           "--node", "plant_sim", "--node", node, "--help", "--ros-args", "-p", "scenario:=flat"],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, (done.returncode, done.stderr[-3000:])
    assert list(cwd.iterdir()) == [] and not (tmp_path / "ros_log").exists()
    assert done.stdout.startswith(f"usage: ros2 run avic control_chain ... --node {node} ")
    listed = re.findall(r"^  (\w+): ", done.stdout, re.MULTILINE)
    assert listed == [spec.name for spec in node_class(SCRIPTS[node].split(":")[0]).param_specs()]


def test_help_after_ros_args_is_rcls_and_refused_with_one_line(ros_processes):
    """ros2 run's convention: from --ros-args on the arguments are rcl's, which has no --help."""
    exe = Path(sys.executable).with_name("ik_resolver")
    proc = ros_processes.start("ik_resolver", [str(exe), "--ros-args", "--help"])
    assert proc.wait(120) == 2
    lines = proc.stderr().strip().splitlines()
    assert lines == ["ik_resolver: error: unknown ROS arguments after --ros-args: ['--help'] (the program's own, "
                     "e.g. --help, go before --ros-args)"], lines


@pytest.mark.parametrize("script", sorted(s for s in SCRIPTS if node_class(SCRIPTS[s].split(":")[0]) is not None))
def test_a_nodes_unknown_argument_is_refused_in_one_line_before_any_ros_work(tmp_path, script):
    """`plant_sim --bogus` used to start and ignore it: a typo'd option (`-p` without
    --ros-args) ran the node on its defaults. Now one line, exit 2, nothing touched."""
    env = ros_environment(free_domain_id())
    env["ROS_LOG_DIR"] = str(tmp_path / "ros_log")
    env["PYTHONPATH"] = str(ROOT)
    harness = HARNESS.replace("sys.argv = [sys.argv[2], sys.argv[3]]", "sys.argv = sys.argv[2:]")
    done = subprocess.run([sys.executable, "-c", harness, SCRIPTS[script], script, "-p", "scenario:=flat",
                           "--ros-args", "-p", "scenario:=flat"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert done.stderr.splitlines() == [
        f"{script}: error: unrecognized arguments: -p scenario:=flat (a node takes its parameters after "
        "--ros-args: -p NAME:=VALUE or --params-file FILE; --help lists them)"]


def test_a_composed_nodes_unknown_argument_is_refused_in_one_line(tmp_path):
    env = ros_environment(free_domain_id())
    env["PYTHONPATH"] = str(ROOT)
    harness = HARNESS.replace("sys.argv = [sys.argv[2], sys.argv[3]]", "sys.argv = sys.argv[2:]")
    done = subprocess.run([sys.executable, "-c", harness, SCRIPTS["control_chain"], "control_chain",
                           "--node", "ik_resolver", "--ros-args", "-p", "scenario:=flat", "--",
                           "--bogus", "--node", "recorder"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert done.stderr.splitlines() == [
        "control_chain: error: --node ik_resolver: unrecognized arguments: --bogus (a node takes its parameters "
        "after --ros-args: -p NAME:=VALUE or --params-file FILE)"]
