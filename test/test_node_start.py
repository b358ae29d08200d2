"""Start-up runs once even when the start timer fires twice.

Observed once in ~12 hardware runs: servo_bridge crashed at start-up with `RuntimeError:
threads can only be started once` in try_start. Under rclpy's EventsExecutor a timer that
destroys itself in its callback can still have an event queued, so the callback runs again.
Each case builds the node in a process of its own and runs its start callback twice, as the
executor did."""
import sys
import textwrap

import pytest

CASES = {
    "servo_bridge": """
        import can
        from avic_control.scenario import load_scenario
        from avic_hw_bridge.emulated.profiles import build_emulator
        from avic_hw_bridge.hardware import DriveConfig
        from avic_hw_bridge.nodes.servo_bridge import ServoBridge

        sc = load_scenario("flat")
        emulator = build_emulator("epos4", can.Bus(interface="virtual", channel="start-twice"), sc,
                                  scalings=DriveConfig.from_scenario(sc).scalings).start()
        rclpy.init(args=["--ros-args", "-p", "interface:=virtual", "-p", "channel:=start-twice",
                         "-p", "expected_subscribers:=0", "-p", 'wait_ready:=[""]'])
        node = ServoBridge()
        node.try_start()
        node.try_start()
        assert node.loop.bridge.state == "ENABLING", node.loop.bridge.state
        node.destroy_node()
        emulator.close()
    """,
    "plant_sim": """
        from sensor_msgs.msg import JointState
        from avic_sim.nodes.plant_sim import PlantSim

        rclpy.init(args=["--ros-args", "-p", 'wait_for:=["/clock=0"]', "-p", 'wait_ready:=[""]',
                         "-p", "settle_s:=0.0", "-p", "lockstep:=false"])
        node = PlantSim()
        node.create_publisher(JointState, "/joint_command", 10)   # the graph is complete
        while node.sub_cmd.get_publisher_count() < 1:
            time.sleep(0.01)
        node.try_start()
        timers = len(list(node.timers))   # resend and the free-run tick
        node.try_start()
        assert len(list(node.timers)) == timers, (timers, len(list(node.timers)))
        node.destroy_node()
    """,
}


@pytest.mark.parametrize("node", CASES)
def test_the_start_callback_run_twice_starts_once(ros_processes, node):
    code = "import time\nimport rclpy\n" + textwrap.dedent(CASES[node]) + "print('started once')\n"
    proc = ros_processes.start(node, [sys.executable, "-c", code])
    assert proc.wait(60) == 0, proc.stderr()[-3000:]
    assert "started once" in proc.stdout()
