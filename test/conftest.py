"""Shared pytest fixtures. ROS fixtures (rclpy is imported only by tests that use them):

- ros_domain: a ROS domain id of this test alone (`free_domain_id()`).
- ros_processes: a `RosProcessGroup` on that domain; its processes' stdout/stderr are under
  tmp_path; teardown stops only the PIDs the test started (SIGTERM, then SIGKILL).
- ros_client: an rclpy node in the test process on the same domain and loopback profile,
  in its own context (for parameter clients, probes, ...).
- capnotes: capsys without the lines a command says while it works (avic_ros.progress.phase:
  `avic analyze: reading ...`), for a test of its notes and errors alone.
"""
from __future__ import annotations

import os
import re

import pytest
from ros_processes import RosProcessGroup


@pytest.fixture
def ros_domain() -> int:
    from avic_ros.env import free_domain_id

    return free_domain_id()


@pytest.fixture
def ros_processes(ros_domain, tmp_path):
    group = RosProcessGroup(ros_domain, tmp_path / "ros_processes")
    try:
        yield group
    finally:
        group.stop_all()


WORKING = re.compile(r"avic analyze: (reading .*|computing the metrics|drawing the figures into .*)(, \d+ s)?\n")
"""What `avic analyze` says while it works (its phases), each line whole."""


class CapNotes:
    def __init__(self, capsys):
        self.capsys = capsys

    def readouterr(self):
        captured = self.capsys.readouterr()
        return captured._replace(err="".join(line for line in captured.err.splitlines(keepends=True)
                                             if not WORKING.fullmatch(line)))


@pytest.fixture
def capnotes(capsys):
    return CapNotes(capsys)


class RosClient:
    """An rclpy node in the test process, with a single-threaded executor to spin it."""

    def __init__(self, context, node, executor):
        self.context = context
        self.node = node
        self.executor = executor

    def spin_until(self, future, timeout_s: float):
        """Spin until `future` is done; return its result (AssertionError on timeout)."""
        self.executor.spin_until_future_complete(future, timeout_sec=timeout_s)
        assert future.done(), f"no answer within {timeout_s} s"
        return future.result()


@pytest.fixture
def ros_client(ros_domain, tmp_path, monkeypatch):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from avic_ros.env import ros_environment

    # Fast DDS and rcl read these from this process's environment (the XML only once per
    # process, at the first participant: it is the same file for every test).
    env = ros_environment(ros_domain, os.environ)
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                 "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
        monkeypatch.setenv(name, env[name])
    for name in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER", "ROS_SUPER_CLIENT"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("pytest_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield RosClient(context, node, executor)
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
