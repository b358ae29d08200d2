"""Composition (avic_ros.composition, the control_chain container): each node with its own
command line, failures named; the argument grammar of control_chain. The chain itself runs in
test_scripts.py (run_sim.sh --composed against the batch run) and test_hw_graph.py."""
from __future__ import annotations

from pathlib import Path

import pytest

from avic_bringup.control_chain import COMPONENTS, main, parse

DEMO = Path(__file__).with_name("demo_nodes.py")
START_TIMEOUT_S = 30.0


def test_control_chain_splits_its_command_line_at_each_node():
    argv = ["--node", "ik_resolver", "--ros-args", "-p", "ik:=dls", "--node", "plant_sim", "--ros-args", "-r", "a:=b"]
    assert parse(argv) == [("ik_resolver", ["--ros-args", "-p", "ik:=dls"]), ("plant_sim", ["--ros-args", "-r", "a:=b"])]
    assert parse(["--node", "servo_bridge"]) == [("servo_bridge", [])]
    for bad, reason in ((["--ros-args"], "before the first --node"), ([], "usage"), (["--node"], "usage"),
                        (["--node", "live_view"], "not a composable node"),
                        (["--node", "ik_resolver", "--node", "ik_resolver"], "given twice")):
        with pytest.raises(ValueError, match=reason):
            parse(bad)


def test_control_chain_refuses_a_bad_command_line_with_exit_2(capsys):
    assert main(["--node", "live_view"]) == 2
    err = capsys.readouterr().err
    assert err == f"control_chain: error: --node live_view: not a composable node (one of {', '.join(COMPONENTS)})\n"


def _chain(group, *nodes):
    argv = ["chain"]
    for name, *params in nodes:
        argv += ["--node", name] + (["--ros-args", *[a for p in params for a in ("-p", p)]] if params else [])
    return group.start_script("chain", DEMO, *argv)


def test_each_composed_node_gets_its_own_parameters_and_the_run_ends_when_both_did(ros_processes):
    chain = _chain(ros_processes, ("listener", "max_messages:=3"),
                   ("talker", "mode:=hello", "burst:=3", "wait_for_subscribers:=1"))
    assert chain.wait(START_TIMEOUT_S) == 0, chain.stderr()
    out = chain.stdout()
    assert [line for line in out.splitlines() if line.startswith("RECEIVED")] == \
        ["RECEIVED hello 1", "RECEIVED hello 2", "RECEIVED hello 3"], out


def test_a_composed_node_that_raises_ends_the_process_with_one_line_naming_it(ros_processes):
    chain = _chain(ros_processes, ("listener", "raise_at:=2"), ("talker", "rate_hz:=50.0", "wait_for_subscribers:=1"))
    assert chain.wait(START_TIMEOUT_S) == 1, chain.stderr()
    last = chain.stderr().strip().splitlines()[-1]
    assert last == "demo_chain: error: listener: a callback raised (RuntimeError: raise_at 2); stopping", last


def test_an_invalid_parameter_of_a_composed_node_exits_2_naming_the_node(ros_processes):
    chain = _chain(ros_processes, ("listener",), ("talker", "rate_hz:=-1.0"))
    assert chain.wait(START_TIMEOUT_S) == 2
    assert chain.stderr().strip().splitlines()[-1].startswith(
        "demo_chain: error: talker: invalid parameter 'rate_hz' = -1.0"), chain.stderr()
