"""Parameters a node does not declare are refused at start (runtime.declare_parameters): by the
node's own section of a params file, by a wildcard (`/**:`) one, or by -p; ROS's own pass; every
shipped config/*.yaml passes against its node's specs.

The in-process cases build a bare rclpy Node of the node's name with the same command line
(its own cli_args, as control_chain gives each node) and declare the node class's specs on it:
what AvicNode.__init__ does first, without the node's devices or topics."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml

from avic_hw_bridge.nodes.ft_sensor_driver import FtSensorDriver
from avic_hw_bridge.nodes.servo_bridge import ServoBridge
from avic_ros.nodes.ik_resolver import IkResolverNode
from avic_ros.nodes.impedance_controller import ImpedanceController
from avic_sim.nodes.live_view import LiveView
from avic_sim.nodes.plant_sim import PlantSim
from avic_sim.nodes.recorder import Recorder

ROOT = Path(__file__).resolve().parents[1]
NODES = {cls.NAME: cls for cls in (IkResolverNode, ImpedanceController, FtSensorDriver, ServoBridge, LiveView,
                                   PlantSim, Recorder)}
WILDCARD = {   # what scripts/run_hw.sh writes in its `/**:` section, and a QoS override
    "scenario": "flat", "rate_hz": 0.0, "set": [""], "use_sim_time": True, "stop_after_s": 0.0,
    "qos_overrides": {"/joint_states": {"subscription": {"depth": 10}}},
}


def declare(ros_client, node_class, params_file: Path):
    """runtime.declare_parameters of node_class's specs on a bare node named as it is, started
    with `--ros-args --params-file params_file`; the values."""
    from rclpy.node import Node

    from avic_ros.runtime import declare_parameters

    node = Node(node_class.NAME, context=ros_client.context, use_global_arguments=False,
                cli_args=["--ros-args", "--params-file", str(params_file)])
    try:
        return declare_parameters(node, node_class.param_specs())
    finally:
        node.destroy_node()


def params_file(tmp_path, sections: dict) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({key: {"ros__parameters": values} for key, values in sections.items()}))
    return path


CONFIGS = sorted(p for p in (ROOT / "config").glob("*.yaml")
                 if any(isinstance(v, dict) and "ros__parameters" in v for v in yaml.safe_load(p.read_text()).values()))


def test_every_node_config_is_known():
    assert {p.stem for p in CONFIGS} == set(NODES)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_passes_its_nodes_specs(ros_client, config):
    sections = yaml.safe_load(config.read_text())
    node_class = NODES[config.stem]
    values = declare(ros_client, node_class, config)
    for name, value in sections[node_class.NAME]["ros__parameters"].items():
        if name != "use_sim_time":
            assert values[name] == value, name


def test_a_wildcard_section_of_what_every_node_declares_passes_every_node(ros_client, tmp_path):
    path = params_file(tmp_path, {"/**": WILDCARD, "servo_bridge": {"command_timeout_s": 0.5}})
    for node_class in NODES.values():
        values = declare(ros_client, node_class, path)
        assert values["scenario"] == "flat" and values["set"] == [""], node_class.NAME
    assert declare(ros_client, ServoBridge, path)["command_timeout_s"] == 0.5


def test_a_wildcard_key_a_node_does_not_declare_is_refused_by_that_node(ros_client, tmp_path):
    from avic_ros.runtime import ParameterError

    path = params_file(tmp_path, {"/**": dict(WILDCARD, command_timeout_s=0.5)})
    assert declare(ros_client, ServoBridge, path)["command_timeout_s"] == 0.5
    with pytest.raises(ParameterError) as refused:
        declare(ros_client, IkResolverNode, path)
    assert (refused.value.name, refused.value.value, refused.value.node) == ("command_timeout_s", 0.5, "ik_resolver")
    assert str(refused.value) == ("ik_resolver: invalid parameter 'command_timeout_s' = 0.5: not a parameter of "
                                  "this node; --help lists them")


def test_every_undeclared_name_is_named_each_with_its_closest_declared_one(ros_client, tmp_path):
    from avic_ros.runtime import ParameterError

    path = params_file(tmp_path, {"ik_resolver": {"stop_after": 1.0, "k1": 0.5, "zzz": 1}})
    with pytest.raises(ParameterError) as refused:
        declare(ros_client, IkResolverNode, path)
    assert str(refused.value) == ("ik_resolver: invalid parameter 'stop_after' = 1.0: not a parameter of this node "
                                  "(did you mean 'stop_after_s'?); nor is 'zzz'; --help lists them")


def test_a_typo_in_a_params_file_ends_the_node_at_start_with_one_line_and_exit_2(ros_processes, tmp_path):
    """servo_bridge with `command_timeout` (for command_timeout_s): refused before any device work."""
    path = params_file(tmp_path, {"servo_bridge": {"command_timeout": 0.1}})
    proc = ros_processes.start("servo_bridge", [str(Path(sys.executable).with_name("servo_bridge")),
                                                "--ros-args", "--params-file", str(path)])
    assert proc.wait(120) == 2, proc.stderr()[-3000:]
    lines = proc.stderr().strip().splitlines()
    assert lines == ["servo_bridge: error: servo_bridge: invalid parameter 'command_timeout' = 0.1: not a parameter "
                     "of this node (did you mean 'command_timeout_s'?); --help lists them"], lines
