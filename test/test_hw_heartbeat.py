"""Heartbeat supervision both ways, with a real process killed in the middle of its run.

- The drives' side (kill -9 drive_emulator): servo_bridge finds the drives gone (their feedback
  missing for 20 cycles, before their heartbeat's 0.25 s time-out), latches the fault,
  quick-stops and ends its run with exit code 1, naming the drives. (Under run_hw.sh the
  script sees the killed process first and names it; a lost drive on a live bus is
  test_hw_graph's heartbeat_loss case.)
- The master's side (kill -9 servo_bridge, alone or in a control_chain process): every emulated EPOS4 consumes the bridge's heartbeat
  (0x1016:1, which the bridge configures: heartbeat_timeout_s), so each one enters FAULT and
  sends an EMCY with error code 0x8130 (CiA 301: heartbeat error) once it stops.
"""
import os
import re
import signal
import socket
import struct
import time

import can
import pytest
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP

HEARTBEAT_ERROR = 0x8130


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _emulator(ros_processes, port, *args):
    emulator = ros_processes.start_module(
        "drive_emulator", "avic_hw_bridge.nodes.drive_emulator", "--scenario", "flat", "--profile", "epos4",
        "--interface", "udp_multicast", "--channel", DEFAULT_GROUP, "--port", str(port), "--netft-port", "0", *args)
    emulator.wait_for_output(r"^READY", 60)
    return emulator


def _bridge(ros_processes, port, *params, composed=False):
    """servo_bridge alone on the emulated bus (no graph to wait for), free-run; composed: the one
    node of a control_chain process."""
    args = ["--ros-args", "-p", "interface:=udp_multicast", "-p", f"channel:={DEFAULT_GROUP}", "-p", f"udp_port:={port}",
            "-p", "expected_subscribers:=0", "-p", 'wait_ready:=[""]', "-p", "use_sim_time:=false"]
    for p in params:
        args += ["-p", p]
    if composed:
        return ros_processes.start_module("control_chain", "avic_bringup.control_chain",
                                          "--node", "servo_bridge", *args)
    return ros_processes.start_module("servo_bridge", "avic_hw_bridge.nodes.servo_bridge", *args)


def test_killing_the_drives_process_latches_the_heartbeat_fault_and_ends_the_run(ros_processes):
    port = _free_udp_port()
    emulator = _emulator(ros_processes, port)
    # no command comes: the watchdog at its longest (10 s) keeps it from tripping first
    bridge = _bridge(ros_processes, port, "command_timeout_s:=10.0")
    bridge.wait_for_output(r"drives enabled", 60, stream="stderr")
    time.sleep(1.0)   # in the middle of the run
    emulator.signal(signal.SIGKILL)
    killed = time.monotonic()
    assert bridge.wait(10) == 1, bridge.stderr()[-3000:]
    took = time.monotonic() - killed
    err = bridge.stderr()
    # the free-run cycle thread said what real-time practice took effect (avic_control.realtime)
    assert re.search(r"\[servo_bridge\]: real time: scheduler SCHED_OTHER \(SCHED_FIFO not asked for\); memory "
                     r"(not )?locked.*; gc frozen heap, collector off", err), err[-3000:]
    # at 1 kHz the missing feedback (20 cycles) shows before the heartbeat's 0.25 s time-out
    assert re.search(r"servo_bridge: error: HardwareFault: FAULT: drive \d (feedback lost \(\d+ cycles\)|silent "
                     r"\(heartbeat lost\)).*; drives quick-stopped", err), err[-3000:]
    # the detection (the line above names it), the quick stop and the clean-up: 2.0 s on a loaded
    # machine, mostly the process's teardown; a hang would take the 10 s of the wait
    assert took < 5.0, took


@pytest.mark.parametrize("composed", [False, True], ids=["servo_bridge", "control_chain"])
def test_killing_the_bridge_faults_every_drive_with_a_heartbeat_emcy(ros_processes, tmp_path, composed):
    port = _free_udp_port()
    emulator = _emulator(ros_processes, port)
    with can.Bus(interface="udp_multicast", channel=DEFAULT_GROUP, port=port) as listener:
        bridge = _bridge(ros_processes, port, "command_timeout_s:=10.0", composed=composed)
        # running: the drives enabled, NMT operational, the bridge's heartbeat (0x77F) on the bus
        deadline = time.monotonic() + 60
        beats = 0
        while beats < 10:
            assert time.monotonic() < deadline and bridge.running(), bridge.stderr()[-3000:]
            msg = listener.recv(0.5)
            beats += msg is not None and msg.arbitration_id == 0x700 + 127
        bridge.signal(signal.SIGKILL)
        killed = time.monotonic()
        emcy = {}
        while len(emcy) < 3 and time.monotonic() - killed < 5.0:
            msg = listener.recv(0.2)
            if msg is not None and 0x81 <= msg.arbitration_id <= 0x83 and len(msg.data) >= 3:
                code, register = struct.unpack_from("<HB", bytes(msg.data))
                if code == HEARTBEAT_ERROR:
                    emcy[msg.arbitration_id - 0x80] = (time.monotonic() - killed, register)
    assert sorted(emcy) == [1, 2, 3], (emcy, emulator.stderr()[-2000:])
    # heartbeat_timeout_s (0.25 s) after the last beat, plus the emulator's 10 ms double check;
    # the error register: generic and communication error
    assert all(t < 2.0 and register & 0x11 == 0x11 for t, register in emcy.values()), emcy
    assert emulator.running()


def test_the_emulated_drives_run_every_thread_at_the_fifo_priority_asked_for(ros_processes):
    """drive_emulator --fifo-priority (run_hw.sh --emulate passes 40 in free-run): set before its
    first thread starts, so the CAN receive thread that answers the SYNCs, the Net F/T server and
    the supervisor all inherit it; the READY line says what took effect."""
    emulator = ros_processes.start_module(
        "drive_emulator", "avic_hw_bridge.nodes.drive_emulator", "--scenario", "flat", "--profile", "epos4",
        "--interface", "udp_multicast", "--channel", DEFAULT_GROUP, "--port", str(_free_udp_port()),
        "--netft-port", str(_free_udp_port()), "--fifo-priority", "30")
    line = emulator.wait_for_output(r"^READY.*", 60).group(0)
    if os.geteuid() != 0:
        assert "SCHED_FIFO refused" in line, line
        return
    assert line.rstrip().endswith("; scheduler SCHED_FIFO 30"), line
    pid = emulator.pid
    fifo = [t for t in map(int, os.listdir(f"/proc/{pid}/task")) if os.sched_getscheduler(t) == os.SCHED_FIFO]
    assert pid in fifo and len(fifo) >= 4        # main, CAN receive, Net F/T server, supervisor (not:
    assert {os.sched_getparam(t).sched_priority for t in fifo} == {30}   # numpy's BLAS pool, made at import)
