"""servo_bridge and ft_sensor_driver as managed nodes, stepped through their lifecycle services
(lifecycle_msgs ChangeState / GetState, avic_control.ros.lifecycle.LifecycleClient) from this
process, as `ros2 lifecycle set` would.

servo_bridge runs against a real drive_emulator process; the drives' states are read off the
emulated CAN bus (each TPDO1's statusword, the bridge's heartbeat 0x77F, SYNC 0x080), not from
the bridge. ft_sensor_driver talks to a UDP socket of this test standing in for the Net F/T.
"""
import socket
import struct
import threading
import time

import can
import pytest
from avic_hw_bridge.drives.epos4 import decode_state
from avic_hw_bridge.ft_sources.netft import CMD_START_REALTIME, CMD_STOP, decode_request, encode_record
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP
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
    from avic_control.ros.lifecycle import LifecycleClient

    return LifecycleClient(ros_client.node, ros_client.executor)


def test_servo_bridge_steps_through_its_lifecycle_services(ros_processes, lifecycle):
    port = _free_udp_port()
    _emulator(ros_processes, port)
    with can.Bus(interface="udp_multicast", channel=DEFAULT_GROUP, port=port) as listener:
        log = BusLog(listener)
        try:
            bridge = _bridge(ros_processes, port, "autostart:=false", "command_timeout_s:=10.0")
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

    from avic_control.ros.messages import to_ns, to_time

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
