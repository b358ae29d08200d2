"""servo_bridge and ft_sensor_driver as managed nodes, stepped through their lifecycle services
(lifecycle_msgs ChangeState / GetState, avic_ros.lifecycle.LifecycleClient) from this
process, as `ros2 lifecycle set` would.

servo_bridge runs against a real drive_emulator process; the drives' states are read off the
emulated CAN bus (each TPDO1's statusword, the bridge's heartbeat 0x77F, SYNC 0x080), not from
the bridge. ft_sensor_driver talks to a UDP socket of this test standing in for the Net F/T.

A transition the node's state lacks is refused with the reason, the node unharmed (TABLE: every
labelled transition out of every primary state, on both nodes; finalized with the process alive
on lifecycle_probe, whose cleanup can be made to fail).
"""
import json
import socket
import struct
import threading
import time
from pathlib import Path

import can
import pytest
from avic_hw_bridge.drives.epos4 import decode_state
from avic_hw_bridge.ft_sources.netft import CMD_START_REALTIME, CMD_STOP, decode_request, encode_record
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP
from test_hw_graph import start_lockstep_run
from test_hw_heartbeat import _bridge, _emulator, _free_udp_port

MASTER_HEARTBEAT = 0x700 + 127
SYNC = 0x080
DRIVES = (1, 2, 3)


class BusLog:
    """Every frame on the emulated bus, with its arrival time (time.monotonic())."""

    def __init__(self, bus: can.BusABC):
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()
        self.notifier = can.Notifier(bus, [self._on], timeout=0.05)

    def _on(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def count(self, can_id: int, since: float) -> int:
        with self._lock:
            return sum(1 for t, i, _ in self.frames if i == can_id and t >= since)

    def states(self, node_id: int, since: float) -> list[str]:
        """The drive's CiA 402 state in force at `since` (its last TPDO1 before), then that of
        each TPDO1 after, repeats collapsed. A drive at rest sends TPDO1 (transmission type 255)
        only when a mapped value changes, so the state at `since` may have come long before."""
        out = []
        with self._lock:
            for t, i, data in self.frames:
                if i == 0x180 + node_id and len(data) >= 2:
                    state = decode_state(struct.unpack_from("<H", data)[0])
                    if t < since:
                        out[:] = [state]
                    elif not out or out[-1] != state:
                        out.append(state)
        return out

    def wait_states(self, state, since: float, timeout_s: float = 10.0) -> None:
        """Until every drive's last state since `since` is `state` (or one of a tuple of them): this
        process's receive thread may still be behind the bus when a service call returns."""
        states = (state,) if isinstance(state, str) else tuple(state)
        deadline = time.monotonic() + timeout_s
        while not all(self.states(n, since)[-1:] and self.states(n, since)[-1] in states for n in DRIVES):
            assert time.monotonic() < deadline, {n: self.states(n, since) for n in DRIVES}
            time.sleep(0.02)


@pytest.fixture
def lifecycle(ros_client):
    from avic_ros.lifecycle import LifecycleClient

    return LifecycleClient(ros_client.node, ros_client.executor)


LIFECYCLE_RATE_HZ = 250.0
"""The cycle rate of the lifecycle test: its transitions, not the loop's timing, are under test.
At 1 kHz, beside two busy loops and the suite, a 21 ms stall of the free-run loop latched
'feedback lost' (21 cycles) and quick-stopped the drives before the test's deactivate."""
LIFECYCLE_CUTOFF = "sensor.cutoff_hz=100.0"   # below the Nyquist frequency of 250 Hz


def test_servo_bridge_steps_through_its_lifecycle_services(ros_processes, lifecycle):
    port = _free_udp_port()
    _emulator(ros_processes, port, "--rate", f"{LIFECYCLE_RATE_HZ:g}", "--set", LIFECYCLE_CUTOFF)
    with can.Bus(interface="udp_multicast", channel=DEFAULT_GROUP, port=port) as listener:
        log = BusLog(listener)
        try:
            bridge = _bridge(ros_processes, port, "autostart:=false", "command_timeout_s:=10.0",
                             f"rate_hz:={LIFECYCLE_RATE_HZ}", f'set:=["{LIFECYCLE_CUTOFF}"]')
            assert lifecycle.get("servo_bridge", 30.0) == "unconfigured"
            t = time.monotonic()
            time.sleep(0.3)
            assert log.count(MASTER_HEARTBEAT, t) == 0        # the bus is not opened before configure

            # configure: the bus opened and the drives set up (the bridge's 50 ms heartbeat), no cycle
            assert lifecycle.set("servo_bridge", "configure") == (True, "")
            assert lifecycle.get("servo_bridge") == "inactive"
            t = time.monotonic()
            time.sleep(0.5)
            assert log.count(MASTER_HEARTBEAT, t) >= 5 and log.count(SYNC, t) == 0

            # activate: the cycle runs and every drive reaches OPERATION ENABLED
            t = time.monotonic()
            assert lifecycle.set("servo_bridge", "activate") == (True, "")
            assert lifecycle.get("servo_bridge") == "active"
            log.wait_states("OPERATION ENABLED", t)
            time.sleep(0.3)

            # deactivate: quick stop, then disabled; the cycle stops, the bus (heartbeat) stays
            t = time.monotonic()
            assert lifecycle.set("servo_bridge", "deactivate") == (True, "")
            done = time.monotonic()
            log.wait_states("SWITCH ON DISABLED", t)
            for n in DRIVES:
                assert log.states(n, t) == ["OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCH ON DISABLED"], \
                    (n, log.states(n, t))
            time.sleep(0.5)
            assert log.count(SYNC, done + 0.1) == 0 and log.count(MASTER_HEARTBEAT, done + 0.1) >= 5
            assert lifecycle.get("servo_bridge") == "inactive"

            # re-activate without restarting anything: enabled again
            t = time.monotonic()
            assert lifecycle.set("servo_bridge", "activate") == (True, "")
            log.wait_states("OPERATION ENABLED", t)

            # deactivate and clean up: the master heartbeat stops, the drives NMT pre-operational (0x7F)
            assert lifecycle.set("servo_bridge", "deactivate") == (True, "")
            assert lifecycle.set("servo_bridge", "cleanup") == (True, "")
            assert lifecycle.get("servo_bridge") == "unconfigured"
            t = time.monotonic()
            time.sleep(0.4)
            assert log.count(MASTER_HEARTBEAT, t) == 0
            with log._lock:
                nmt = {i - 0x700: d[0] for ts, i, d in log.frames if ts >= t and 0x701 <= i <= 0x703 and d}
            assert nmt == {1: 0x7F, 2: 0x7F, 3: 0x7F}, nmt

            # configured and active again, then shut down from active: the drives stopped, exit 0
            assert lifecycle.set("servo_bridge", "configure") == (True, "")
            t = time.monotonic()
            assert lifecycle.set("servo_bridge", "activate") == (True, "")
            log.wait_states("OPERATION ENABLED", t)
            t = time.monotonic()
            assert lifecycle.set("servo_bridge", "shutdown") == (True, "")
            assert bridge.wait(15) == 0, bridge.stderr()[-3000:]
            log.wait_states(("SWITCH ON DISABLED", "READY TO SWITCH ON"), t)
        finally:
            log.notifier.stop()


def test_servo_bridge_configure_without_drives_stays_unconfigured_with_the_reason(ros_processes, lifecycle):
    port = _free_udp_port()
    bridge = _bridge(ros_processes, port, "autostart:=false")
    assert lifecycle.get("servo_bridge", 30.0) == "unconfigured"
    ok, why = lifecycle.set("servo_bridge", "configure")
    assert not ok
    assert why.startswith("configure failed: SdoCommunicationError: No SDO response received"), why
    assert lifecycle.get("servo_bridge") == "unconfigured" and bridge.running()
    # the drives come: the same node configures now
    _emulator(ros_processes, port)
    assert lifecycle.set("servo_bridge", "configure") == (True, "")
    assert lifecycle.get("servo_bridge") == "inactive"
    # autostart (the default): a failed configure ends the process with the reason
    alone = _bridge(ros_processes, _free_udp_port(), "autostart:=true")
    assert alone.wait(30) == 1
    assert "servo_bridge: error: configure failed: SdoCommunicationError: No SDO response" in alone.stderr()


def test_ft_sensor_driver_opens_its_socket_at_configure_and_closes_it_at_cleanup(ros_processes, ros_client,
                                                                                  lifecycle):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.task import Future
    from sensor_msgs.msg import JointState

    from avic_ros.messages import to_ns, to_time

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sensor:
        sensor.bind(("127.0.0.1", 0))
        sensor.settimeout(5.0)
        ros_processes.start_module(
            "ft_sensor_driver", "avic_hw_bridge.nodes.ft_sensor_driver", "--ros-args", "-p", "autostart:=false",
            "-p", "backend:=netft", "-p", "netft_host:=127.0.0.1", "-p", f"netft_port:={sensor.getsockname()[1]}",
            "-p", "max_sample_age_s:=5.0", "-p", "dropout_timeout_s:=10.0", "-p", "fault_after_s:=60.0",
            "-p", "use_sim_time:=false", "-p", "stop_after_s:=-1.0")
        assert lifecycle.get("ft_sensor_driver", 30.0) == "unconfigured"
        sensor.settimeout(0.3)
        with pytest.raises(socket.timeout):
            sensor.recvfrom(64)                              # no socket, no request before configure
        sensor.settimeout(5.0)
        assert lifecycle.set("ft_sensor_driver", "configure") == (True, "")
        data, driver = sensor.recvfrom(64)
        assert decode_request(data)[0] == CMD_START_REALTIME
        assert lifecycle.set("ft_sensor_driver", "activate") == (True, "")
        assert lifecycle.get("ft_sensor_driver") == "active"

        node = ros_client.node
        wrenches = []
        got = [Future()]

        def on_wrench(msg):
            wrenches.append(to_ns(msg.header.stamp))
            got[0].set_result(True)

        node.create_subscription(WrenchStamped, "/wrench", on_wrench, 10)
        pub = node.create_publisher(JointState, "/joint_states", 10)

        def step() -> int:
            """A fresh RDT record (Fz = 10 N), then a joint state; its stamp."""
            sensor.sendto(encode_record(1, 1, 0, [0, 0, 10_000_000, 0, 0, 0]), driver)
            time.sleep(0.05)
            ns = time.time_ns()
            msg = JointState(position=[0.5, 1.0, -1.0], velocity=[0.0] * 3, effort=[0.0] * 3)
            msg.header.stamp = to_time(ns)
            pub.publish(msg)
            return ns

        deadline = time.monotonic() + 20
        while not wrenches:   # until discovery has matched /joint_states and /wrench
            assert time.monotonic() < deadline, "no /wrench while active"
            got[0] = Future()
            ns = step()
            ros_client.executor.spin_until_future_complete(got[0], timeout_sec=0.5)
        assert wrenches == [ns]

        assert lifecycle.set("ft_sensor_driver", "deactivate") == (True, "")
        got[0] = Future()
        step()
        ros_client.executor.spin_until_future_complete(got[0], timeout_sec=1.0)
        assert wrenches == [ns]                              # inactive: no /wrench

        assert lifecycle.set("ft_sensor_driver", "cleanup") == (True, "")
        assert lifecycle.get("ft_sensor_driver") == "unconfigured"
        requests = []
        while True:                                          # the re-requests queued, then the stop
            command = decode_request(sensor.recvfrom(64)[0])[0]
            requests.append(command)
            if command == CMD_STOP:
                break
        assert set(requests) <= {CMD_START_REALTIME, CMD_STOP}, requests


TABLE = {
    "unconfigured": {"configure": "inactive", "shutdown": "finalized"},
    "inactive": {"cleanup": "unconfigured", "activate": "active", "shutdown": "finalized"},
    "active": {"deactivate": "inactive", "shutdown": "finalized"},
    "finalized": {},
}
"""Every primary state's transitions, in rcl's order, and the state each leads to."""
LABELS = ("configure", "activate", "deactivate", "cleanup", "shutdown")
UNDO = {"configure": "cleanup", "cleanup": "configure", "activate": "deactivate", "deactivate": "activate"}
PATH = {"unconfigured": (), "inactive": ("configure",), "active": ("configure", "activate")}
PROBE = str(Path(__file__).with_name("lifecycle_probe.py"))


def refused(label: str, state: str) -> str:
    return f"{label} refused: not a transition from {state} (valid: {', '.join(TABLE[state]) or 'none'})"


def _lines(text: str, prefix: str) -> list[str]:
    """The lines of `text` that start with `prefix` (Fast DDS may write its own to stdout)."""
    return [line for line in text.splitlines() if line.startswith(prefix)]


def _managed(ros_processes, name: str):
    """`name` started unconfigured (autostart false), on what it needs (servo_bridge: the drive
    emulator; ft_sensor_driver: the sim backend, no device)."""
    if name == "servo_bridge":
        port = _free_udp_port()
        _emulator(ros_processes, port)
        return _bridge(ros_processes, port, "autostart:=false", "command_timeout_s:=10.0", "stop_after_s:=-1.0")
    return ros_processes.start_module("ft_sensor_driver", "avic_hw_bridge.nodes.ft_sensor_driver", "--ros-args",
                                      "-p", "autostart:=false", "-p", "use_sim_time:=false", "-p", "stop_after_s:=-1.0")


@pytest.mark.parametrize("state", ["unconfigured", "inactive", "active"])
@pytest.mark.parametrize("name", ["servo_bridge", "ft_sensor_driver"])
def test_every_transition_out_of_a_state_is_refused_with_the_reason_or_done(ros_processes, lifecycle, name,
                                                                            state):
    """From `state`: each label it lacks answers success=false with the node's reason, the state
    and the process unchanged, one line in its log; each it has is done (and undone); shutdown
    last: finalized, the process ends 0."""
    node = _managed(ros_processes, name)
    assert lifecycle.get(name, 30.0) == "unconfigured"
    for label in PATH[state]:
        assert lifecycle.set(name, label) == (True, "")
    assert lifecycle.get(name) == state
    lacks = [label for label in LABELS if label not in TABLE[state]]
    for label in lacks:
        assert lifecycle.set(name, label) == (False, refused(label, state))
        assert lifecycle.get(name) == state and node.running(), node.stderr()[-3000:]
    for label, goal in TABLE[state].items():
        if label != "shutdown":
            assert lifecycle.set(name, label) == (True, "")
            assert lifecycle.get(name) == goal
            assert lifecycle.set(name, UNDO[label]) == (True, "")
            assert lifecycle.get(name) == state
    assert lifecycle.set(name, "shutdown") == (True, "")
    assert node.wait(30) == 0, node.stderr()[-3000:]
    log = node.stderr()
    assert [line.split("]: ")[-1] for line in log.splitlines() if "refused" in line] == \
        [refused(label, state) for label in lacks], log[-3000:]
    assert "Traceback" not in log and "not registered" not in log, log[-3000:]


def test_a_finalized_node_refuses_every_transition_and_stays(ros_processes, lifecycle):
    """A deactivate that raises, then a cleanup (error processing) that raises: finalized with
    the process alive; every label then answers success=false, `valid: none`."""
    probe = ros_processes.start_script("lifecycle_probe", PROBE, "--ros-args", "-p", "autostart:=false",
                                       "-p", "fail:=[deactivate, cleanup]", "-p", "stop_after_s:=-1.0")
    assert lifecycle.get("lifecycle_probe", 30.0) == "unconfigured"
    assert lifecycle.set("lifecycle_probe", "configure") == (True, "")
    assert lifecycle.set("lifecycle_probe", "activate") == (True, "")
    ok, why = lifecycle.set("lifecycle_probe", "deactivate")   # the first or the second of the node's reasons
    assert not ok and why in ("deactivate failed: RuntimeError: deactivate fails as asked",
                              "error processing (cleanup) failed: RuntimeError: cleanup fails as asked"), why
    assert lifecycle.get("lifecycle_probe") == "finalized"
    for label in LABELS:
        assert lifecycle.set("lifecycle_probe", label) == (False, refused(label, "finalized"))
        assert lifecycle.get("lifecycle_probe") == "finalized" and probe.running(), probe.stderr()[-3000:]
    log = probe.stderr()
    assert "Traceback" not in log and "not registered" not in log, log[-3000:]


def test_avic_lifecycle_prints_the_nodes_line_once(ros_processes, lifecycle):
    """avic_lifecycle: a failed transition in the node's own line, `configure failed: ...` once
    (the line is the node's: `... refused: ...` for a refusal), exit 1."""
    ros_processes.start_script("lifecycle_probe", PROBE, "--ros-args", "-p", "autostart:=false",
                               "-p", "fail:=[configure]", "-p", "stop_after_s:=-1.0")
    assert lifecycle.get("lifecycle_probe", 30.0) == "unconfigured"
    step = ros_processes.start_module("configure", "avic_ros.lifecycle", "set", "lifecycle_probe",
                                      "configure")
    assert step.wait(90) == 1, step.stderr()
    assert "avic_lifecycle: lifecycle_probe: configure failed: RuntimeError: configure fails as asked" \
        in step.stderr().splitlines(), step.stderr()


def test_avic_lifecycle_ends_at_once_after_a_shutdown(ros_processes, lifecycle):
    """`avic_lifecycle set NODE ... shutdown`: the node ends after its shutdown, so the client
    says `now finalized` without asking it (get_state would wait its --timeout), exit 0."""
    probe = ros_processes.start_script("lifecycle_probe", PROBE, "--ros-args", "-p", "autostart:=false",
                                       "-p", "stop_after_s:=-1.0")
    assert lifecycle.get("lifecycle_probe", 30.0) == "unconfigured"
    step = ros_processes.start_module("shutdown", "avic_ros.lifecycle", "set", "lifecycle_probe",
                                      "configure", "shutdown", "--timeout", "300")
    assert step.wait(90) == 0, step.stderr()
    assert _lines(step.stdout(), "lifecycle_probe: ") == ["lifecycle_probe: configure: now inactive",
                                                          "lifecycle_probe: shutdown: now finalized"]
    assert probe.wait(30) == 0, probe.stderr()[-3000:]


def test_the_nodes_own_triggers_are_refused_too(ros_client, ros_domain):
    """trigger_*() of a transition the state lacks (what autostart calls): FAILURE, the reason in
    `failure`, the state unchanged; from finalized every one of them (rclpy's trigger_shutdown
    raises there)."""
    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.signals import SignalHandlerOptions

    from lifecycle_probe import LifecycleProbe

    ok, no = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
    rclpy.init(args=["lifecycle_probe", "--ros-args", "-p", "autostart:=false"], domain_id=ros_domain,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = LifecycleProbe()
        state = lambda: node._state_machine.current_state[1]  # noqa: E731
        try:
            assert node.trigger_activate() == no and state() == "unconfigured"
            assert node.failure == refused("activate", "unconfigured")
            assert node.trigger_configure() == ok and state() == "inactive"
            assert node.trigger_configure() == no and node.failure == refused("configure", "inactive")
            assert node.trigger_activate() == ok and node.trigger_cleanup() == no and state() == "active"
            assert node.failure == refused("cleanup", "active")
            assert node.trigger_shutdown() == ok and state() == "finalized"
            for label in LABELS:
                assert getattr(node, f"trigger_{label}")() == no and state() == "finalized"
                assert node.failure == refused(label, "finalized")
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_rclpy_still_raises_on_a_transition_the_state_lacks(ros_client):
    """Why AvicLifecycleNode asks `lifecycle.refusal` first (the work-around there): rclpy's own
    lifecycle node raises RCLError instead of refusing. When this fails, rclpy refuses by itself
    and the work-around can go."""
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.lifecycle import LifecycleNode

    node = LifecycleNode("plain_lifecycle", context=ros_client.context)
    try:
        with pytest.raises(rclpy_implementation.RCLError, match="Transition is not registered"):
            node.trigger_activate()
    finally:
        node.destroy_node()


def test_a_running_hardware_graph_survives_a_transition_its_bridge_lacks(ros_processes, tmp_path):
    """run_hw.sh --emulate (lockstep): `avic_lifecycle set servo_bridge deactivate activate
    activate`, the last while active (right after the first two, which hold the lockstep graph
    for a while: the run cannot end before it): the client stops there, exit 1, the node's reason
    in one line at once (not after its --timeout); the node logs it once, and the run ends
    complete, the drives in RUNNING."""
    out = tmp_path / "run"
    script = start_lockstep_run(ros_processes, out)
    log = out / "servo_bridge.log"
    step = ros_processes.start_module("lifecycle", "avic_ros.lifecycle", "set", "servo_bridge",
                                      "deactivate", "activate", "activate", "--timeout", "300")
    assert step.wait(90) == 1, step.stderr()
    assert _lines(step.stdout(), "servo_bridge: ") == ["servo_bridge: deactivate: now inactive",
                                                       "servo_bridge: activate: now active"], step.stdout()
    assert "avic_lifecycle: servo_bridge: activate refused: not a transition from active " \
           "(valid: deactivate, shutdown)" in step.stderr().splitlines(), step.stderr()
    assert script.wait(180) == 0, script.stderr()[-3000:]
    assert json.loads(script.stdout())["recording"]["complete"]
    text = log.read_text()
    assert [line.split("]: ")[-1] for line in text.splitlines() if "refused" in line] == \
        [refused("activate", "active")], text[-3000:]
    assert text.count("drives enabled") == 2 and "callback raised" not in text, text[-3000:]
    assert "'state': 'RUNNING'" in text.split("done: ")[-1], text[-3000:]
