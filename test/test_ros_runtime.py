"""avic_ros.runtime and avic_ros.env, with real node processes.

The nodes are test/demo_nodes.py (a timer-driven talker, a timer-free listener), each run as
its own OS process on the loopback Fast DDS profile and a domain of its own per test.
"""
from __future__ import annotations

import math
import os
import shlex
import signal
import socket
import time
from pathlib import Path

import pytest

from avic_ros import env as ros_env
from avic_ros.env import (free_domain_id, is_safe_domain_id, metatraffic_unicast_port, profile_path,
                                  ros_environment)

DEMO = Path(__file__).with_name("demo_nodes.py")
REPO_ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 20.0  # process start (rclpy import, bootstrap) plus 1-3 s discovery


# --- ros_env ---------------------------------------------------------------------------

def test_ros_environment_sets_loopback_profile_and_domain():
    base = {"PATH": "/bin", "ROS_STATIC_PEERS": "10.0.0.7", "ROS_LOCALHOST_ONLY": "1"}
    env = ros_environment(42, base)
    assert env["ROS_DOMAIN_ID"] == "42"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(profile_path().resolve())
    assert env["FASTDDS_DEFAULT_PROFILES_FILE"] == env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert "ROS_STATIC_PEERS" not in env and "ROS_LOCALHOST_ONLY" not in env
    assert env["PATH"] == "/bin" and "ROS_DOMAIN_ID" not in base  # a copy


def test_ros_environment_domain_choice():
    assert ros_environment(None, {"ROS_DOMAIN_ID": "17"})["ROS_DOMAIN_ID"] == "17"
    assert is_safe_domain_id(int(ros_environment(None, {})["ROS_DOMAIN_ID"]))
    for bad in (-1, 233, 1.5):
        with pytest.raises(ValueError):
            ros_environment(bad, {})
    for bad in ("abc", "-1", "233"):
        with pytest.raises(ValueError, match="domain id"):
            ros_environment(None, {"ROS_DOMAIN_ID": bad})


def test_profile_is_loopback_only():
    text = profile_path().read_text()
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text
    assert "<address>127.0.0.1</address>" in text and "<type>SHM</type>" in text


def test_free_domain_id_skips_a_domain_in_use(monkeypatch):
    # a fresh record of issued ids: the suite's earlier tests may have drawn all 118 already, and
    # then a draw repeats one (issued ids only come last)
    monkeypatch.setattr(ros_env, "_issued", set())
    ids = {free_domain_id() for _ in range(20)}
    assert len(ids) == 20 and all(is_safe_domain_id(d) and d != 0 for d in ids)
    # occupy the discovery port of participant 0 of one domain: it must not be handed out
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        for _ in range(20):  # another test session may take the one we drew first
            busy = free_domain_id()
            try:
                holder.bind(("127.0.0.1", metatraffic_unicast_port(busy)))
                break
            except OSError:
                continue
        else:
            pytest.fail("could not occupy any domain's discovery port")
        ros_env._issued.discard(busy)  # make it a preferred draw again
        assert busy not in {free_domain_id() for _ in range(100)}


# --- ParamSpec (no ROS graph) ----------------------------------------------------------

def test_param_spec_checks():
    from rclpy.parameter import Parameter

    from avic_ros.runtime import ParamSpec

    rate = ParamSpec("rate_hz", float, 1000.0, "rate", range=(1.0, 1000.0))
    assert rate.check(1000.0) is None and rate.check(1.0) is None
    assert "must be in [1.0, 1000.0]" in rate.check(0.5)
    assert "NaN" in rate.check(math.nan)
    assert "write 5.0" in rate.check(5)
    gains = ParamSpec("k", Parameter.Type.DOUBLE_ARRAY, [1.0, 2.0], "gains", range=(0.0, 10.0))
    assert gains.check([0.0, 10.0]) is None and gains.check([]) is None
    assert "element 11.0" in gains.check([1.0, 11.0])
    odd = ParamSpec("n", int, 3, "odd", validator=lambda v: None if v % 2 else "must be odd")
    assert odd.check(4) == "must be odd"
    with pytest.raises(ValueError, match="default"):
        ParamSpec("rate_hz", float, 0.0, "rate", range=(1.0, 10.0))
    descriptor = rate.descriptor()
    assert descriptor.floating_point_range[0].from_value == 1.0
    assert descriptor.description == "rate"


def test_events_executor_exists():
    from rclpy.experimental import EventsExecutor  # noqa: F401


# --- processes -------------------------------------------------------------------------

def _start(group, role, *ros_args):
    argv = [role]
    if ros_args:
        argv += ["--ros-args", *[a for p in ros_args for a in ("-p", p)]]
    return group.start_script(role, DEMO, *argv)


def _rtps_ports(domain_id: int) -> range:
    base = 7400 + 250 * domain_id
    return range(base, base + 250)


def test_message_crosses_on_loopback_and_sockets_stay_on_loopback(ros_processes):
    listener = _start(ros_processes, "listener", "max_messages:=3")
    talker = _start(ros_processes, "talker", "rate_hz:=50.0", "wait_for_subscribers:=1")
    # the listener stops by itself (its `finished` future) after 3 messages
    assert listener.wait(START_TIMEOUT_S) == 0, listener.stderr()
    assert listener.stdout().count("RECEIVED count") >= 3

    talker.wait_for_output(r"^READY talker", 5.0)
    sockets = talker.udp_sockets()
    domain = ros_processes.domain_id
    rtps = _rtps_ports(domain)
    # the whitelisted transport holds the well-known RTPS ports, on 127.0.0.1 only
    assert ("127.0.0.1", metatraffic_unicast_port(domain, 0)) in sockets or \
        ("127.0.0.1", metatraffic_unicast_port(domain, 1)) in sockets, sockets
    assert all(addr == "127.0.0.1" for addr, port in sockets if port in rtps), sockets
    # The rest not on loopback are the send-only sockets that rmw_fastrtps' own UDPv4
    # transport (added under LOCALHOST) opens on ephemeral ports: no receive port there.
    assert all(port >= 32768 for addr, port in sockets if not addr.startswith("127.")), sockets

    t0 = time.monotonic()
    talker.signal(signal.SIGTERM)
    assert talker.wait(5.0) == 0, talker.stderr()     # a prompt exit, not a hang; 5 s for a loaded machine
    assert time.monotonic() - t0 < 5.0


def test_a_subscriber_that_stalls_during_a_burst_still_gets_every_message(ros_processes):
    """Seen in CI: a recording whose every topic but one stopped at step 47 of 501 - the recorder
    stalled under load, the transport dropped what queued for it, and the repair waits for the
    writer's heartbeat (Fast DDS: every 3 s), but the nodes ended 1 s later and their writers
    went with what was never acknowledged. Reproduced here with a listener SIGSTOPped for 0.5 s
    during a 300-message burst: it received ~70. Now writers heartbeat every 50 ms (the Fast DDS
    profile) and run() waits, bounded, for every reliable subscriber's acknowledgement before it
    destroys the node."""
    n = 300
    listener = _start(ros_processes, "listener", f"max_messages:={n}", "depth:=1000")
    listener.wait_for_output(r"^READY listener", START_TIMEOUT_S)
    talker = _start(ros_processes, "talker", f"burst:={n}", "depth:=1000", "wait_for_subscribers:=1")
    talker.wait_for_output(r"^BURST", START_TIMEOUT_S)
    time.sleep(0.05)
    listener.signal(signal.SIGSTOP)
    time.sleep(0.5)
    listener.signal(signal.SIGCONT)
    assert talker.wait(START_TIMEOUT_S) == 0, talker.stderr()
    assert listener.wait(10.0) == 0, f"{listener.stdout().count('RECEIVED')} of {n} received"
    assert [line.split()[-1] for line in listener.stdout().splitlines() if line.startswith("RECEIVED")] == \
        [str(i) for i in range(1, n + 1)]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_stops_timer_free_node(ros_processes, signum):
    listener = _start(ros_processes, "listener")
    listener.wait_for_output(r"^READY listener", START_TIMEOUT_S)
    time.sleep(0.3)  # let it enter the spin loop
    t0 = time.monotonic()
    listener.signal(signum)
    assert listener.wait(5.0) == 0, listener.stderr()   # a prompt exit, not a hang; 5 s for a loaded machine
    assert time.monotonic() - t0 < 5.0
    assert f"stopping on {signal.Signals(signum).name}" in listener.stderr()


def test_sigusr1_prints_every_threads_stack_and_the_node_goes_on(ros_processes):
    listener = _start(ros_processes, "listener")
    listener.wait_for_output(r"^READY listener", START_TIMEOUT_S)
    time.sleep(0.3)
    listener.signal(signal.SIGUSR1)
    stack = listener.wait_for_output(r"^Current thread 0x[0-9a-f]+ \(most recent call first\):\n(.*\n)+", 2.0,
                                     stream="stderr").group(0)
    assert "in run" in stack and "runtime.py" in stack, stack     # the main thread, inside the spin loop
    assert listener.running()
    listener.signal(signal.SIGTERM)
    assert listener.wait(2.0) == 0, listener.stderr()


def test_a_release_stuck_past_its_timeout_ends_the_process_with_every_threads_stack(ros_processes):
    """A node's own clean-up (teardown.Releasing: the recording, the drives) is the run's business:
    stuck past delivery_timeout_s + cleanup_timeout_s (2 + 1 s here), the process ends with exit
    code 1 and every thread's stack, not a hang and not a success."""
    listener = ros_processes.start_script("listener", DEMO, "listener", "--ros-args", "-p", "stuck_in_release_s:=60.0",
                                          extra_env={"DEMO_CLEANUP_TIMEOUT_S": "1.0"})
    listener.wait_for_output(r"^READY listener", START_TIMEOUT_S)
    time.sleep(0.3)
    t0 = time.monotonic()
    listener.signal(signal.SIGTERM)
    assert listener.wait(15.0) == 1, listener.stderr()
    assert time.monotonic() - t0 < 10.0
    err = listener.stderr()
    assert "Timeout (0:00:03)!" in err and "in release" in err, err
    assert "DESTROYING" not in listener.stdout()   # the DDS tear-down never began


@pytest.mark.parametrize("stop, code", [("sigterm", 0), ("raise", 1)])
def test_a_dds_tear_down_stuck_with_the_gil_held_ends_with_the_runs_exit_code(ros_processes, stop, code):
    """Seen: under load Fast DDS's participant deletion hung with the GIL held, and the exit
    code was faulthandler's 1 whatever the run's (teardown.py). Here destroy_node holds the GIL
    for 60 s: the process ends DDS_TEARDOWN_S (1 s here) later with the run's own exit code
    (0 after SIGTERM, 1 after a callback raised) and one line saying so."""
    params = ["-p", "gil_held_in_destroy_s:=60.0"] + (["-p", "raise_at:=1"] if stop == "raise" else [])
    listener = ros_processes.start_script("listener", DEMO, "listener", "--ros-args", *params,
                                          extra_env={"DEMO_DDS_TEARDOWN_S": "1.0"})
    listener.wait_for_output(r"^READY listener", START_TIMEOUT_S)
    if stop == "raise":
        _start(ros_processes, "talker", "rate_hz:=50.0")
    else:
        time.sleep(0.3)
        listener.signal(signal.SIGTERM)
    listener.wait_for_output(r"^DESTROYING cpus=1$", 30.0)   # pinned_to_one_cpu
    t0 = time.monotonic()
    assert listener.wait(15.0) == code, listener.stderr()
    assert time.monotonic() - t0 < 10.0
    lines = listener.stderr().splitlines()
    assert f"demo_listener: the DDS tear-down outlived 1 s; ending with the run's exit code {code}" in lines, lines
    assert not any("Timeout (" in line for line in lines), lines


DONE_PROBE = """
import sys
from rclpy.node import Node
from rclpy.task import Future
from avic_ros.runtime import run

class Done(Node):   # a node whose run ends at once with the exit code argv[1]
    def __init__(self):
        super().__init__("done")
        self.finished = Future()
        self.finished.set_result(int(sys.argv[1]))
"""

SIGNAL_AFTER_RUN_PROBE = DONE_PROBE + """
import os, signal, time
code = run(Done, ["done"], prog="done")
os.kill(os.getpid(), signal.SIGTERM)   # as a script's SIGTERM that comes while the interpreter exits
time.sleep(0.5)
sys.exit(code)
"""


@pytest.mark.parametrize("code", [0, 1])
def test_a_sigterm_after_the_run_leaves_the_exit_code_as_it_is(ros_domain, code):
    """Seen: a recorder whose file was written, SIGTERMed by run_hw.sh while its process exited,
    was reported `killed by SIGTERM`. run() leaves its handlers installed: the run's code stands."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", SIGNAL_AFTER_RUN_PROBE, str(code)], capture_output=True, text=True,
                          timeout=60, env=dict(ros_env.ros_environment(ros_domain), PYTHONPATH=str(REPO_ROOT)))
    assert done.returncode == code, done.stderr


STUCK_EXIT_PROBE = DONE_PROBE + """
import builtins, ctypes
from avic_ros import teardown

class Native:
    def __del__(self):   # destroyed with the builtins, after the default signal handlers are back
        ctypes.PyDLL(None).sleep(30)   # libc's sleep with the GIL held

teardown.INTERPRETER_EXIT_S = 1.0
code = run(Done, ["done"], prog="done")
builtins.stuck = Native()
sys.exit(code)
"""


@pytest.mark.parametrize("code", [0, 1])
def test_an_interpreter_exit_stuck_in_a_destructor_ends_with_the_runs_exit_code(ros_domain, code):
    """Seen in CI: an ft_sensor_driver whose run had ended well hung in its interpreter's exit,
    where the default handlers are back, and the script's SIGTERM 15 s later ended it as killed
    (teardown.bound_interpreter_exit). Here a destructor holds the GIL for 30 s: the process ends
    INTERPRETER_EXIT_S (1 s here) later with the run's exit code and one line saying so."""
    import subprocess
    import sys

    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", STUCK_EXIT_PROBE, str(code)], capture_output=True, text=True,
                          timeout=60, env=dict(ros_env.ros_environment(ros_domain), PYTHONPATH=str(REPO_ROOT)))
    assert done.returncode == code, done.stderr
    assert done.stderr.splitlines()[-1] == \
        f"done: the interpreter's exit outlived 1 s; ending with the run's exit code {code}", done.stderr
    assert time.monotonic() - t0 < 20.0   # 30 s of sleep cut short


EXIT_DEADLINE_PROBE = """
import ctypes, sys, time
from avic_ros.teardown import ExitDeadline
with ExitDeadline(0.2, 9, "probe", "cancelled in time: never printed"):
    pass
time.sleep(0.5)
print("went on", flush=True)
with ExitDeadline(0.3, int(sys.argv[1]), "probe", "100% stuck"):
    ctypes.PyDLL(None).sleep(30)   # libc's sleep with the GIL held
print("not reached", flush=True)
"""


@pytest.mark.parametrize("code", [0, 3])
def test_an_exit_deadline_ends_a_process_whose_gil_is_held_with_its_code(code):
    import subprocess
    import sys

    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", EXIT_DEADLINE_PROBE, str(code)], capture_output=True, text=True,
                          timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)))
    assert done.returncode == code, done.stderr
    assert done.stdout == "went on\n"
    assert done.stderr == "probe: 100% stuck\n"
    assert time.monotonic() - t0 < 20.0   # 30 s of sleep cut short


TEARDOWN_PROBE = """
import json, os, threading
from avic_ros.teardown import _thread_ids, pinned_to_one_cpu
release = threading.Event()
threading.Thread(target=release.wait).start()                   # a thread started before, as DDS's are
affinity = lambda: {t: sorted(os.sched_getaffinity(t)) for t in _thread_ids()}
before = (os.sched_getscheduler(0), affinity())
with pinned_to_one_cpu():
    inside = (os.sched_getscheduler(0), affinity())
after = (os.sched_getscheduler(0), affinity())
release.set()
print(json.dumps({"before": before, "inside": inside, "after": after}))
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_the_dds_tear_down_runs_on_one_cpu_at_its_own_priority_then_the_cpus_are_restored():
    """The work-around for Fast DDS 2.14's set_listener spin at participant deletion (teardown.
    pinned_to_one_cpu): inside, every thread is on the same single CPU and the scheduling
    policy is unchanged (SCHED_IDLE starved beside a busy process); after, as before."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", TEARDOWN_PROBE], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)), check=True).stdout
    probe = json.loads(out)
    (policy, before), (inside_policy, inside), (after_policy, after) = probe["before"], probe["inside"], probe["after"]
    assert len(before) >= 2 and any(len(cpus) >= 2 for cpus in before.values()), before
    assert inside_policy == policy == after_policy
    assert set(inside) == set(before) and len({tuple(c) for c in inside.values()}) == 1, inside
    assert len(next(iter(inside.values()))) == 1, inside
    assert after == before


def test_node_exits_beside_two_busy_loops_end_in_bounded_time_with_their_own_exit_code(ros_processes):
    """Seen with the tear-down's caller at SCHED_IDLE: beside two busy loops of its own session
    (a terminal's, one autogroup of the scheduler) a node whose run was fine took 5-13 s in its
    DDS tear-down, and some exits outlived the clean-up time-out and ended with faulthandler's
    exit code 1. Six listener exits, each with two busy loops in its session: each ends 0 within
    DDS_TEARDOWN_S (5 s) and a margin of its DDS tear-down's start."""
    import sys

    busy = f"{shlex.quote(sys.executable)} -c 'while 1: pass'"
    took = []
    for i in range(6):
        talker = _start(ros_processes, "talker", "rate_hz:=500.0")
        listener = ros_processes.start(f"listener{i}", ["bash", "-c", f"{busy} & {busy} & exec "
                                       f"{shlex.quote(sys.executable)} {shlex.quote(str(DEMO))} listener "
                                       "--ros-args -p max_messages:=200"])
        try:
            listener.wait_for_output(r"^DESTROYING", 90.0)
            t0 = time.monotonic()
            code = listener.wait(60.0)
            took.append(round(time.monotonic() - t0, 2))
        finally:
            os.killpg(listener.pid, signal.SIGKILL)   # the busy loops, in the listener's process group
        assert code == 0, (took, listener.stderr())
        talker.signal(signal.SIGTERM)
        talker.wait(30.0)
    assert max(took) < 8.0, took


@pytest.mark.parametrize("override, name, value", [
    ("rate_hz:=-1.0", "rate_hz", "-1.0"),
    ("rate_hz:=5", "rate_hz", "5"),
    ("mode:=shout", "mode", "shout"),
])
def test_invalid_parameter_at_start_exits_nonzero(ros_processes, override, name, value):
    talker = _start(ros_processes, "talker", override)
    code = talker.wait(START_TIMEOUT_S)
    lines = [line for line in talker.stderr().splitlines() if line.strip()]
    assert code == 2, talker.stderr()
    assert len(lines) == 1, lines
    assert f"'{name}'" in lines[0] and value in lines[0], lines[0]


def test_runtime_parameter_change_is_validated(ros_processes, ros_client):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    talker = _start(ros_processes, "talker", "rate_hz:=20.0")
    talker.wait_for_output(r"^READY talker", START_TIMEOUT_S)
    client = AsyncParameterClient(ros_client.node, "talker")
    assert client.wait_for_services(timeout_sec=10.0), "talker's parameter services not found"

    def set_one(name, value):
        future = client.set_parameters([Parameter(name, value=value)])
        return ros_client.spin_until(future, 10.0).results[0]

    out_of_range = set_one("rate_hz", -5.0)
    assert not out_of_range.successful
    assert "rate_hz" in out_of_range.reason and "range" in out_of_range.reason, out_of_range.reason
    not_a_choice = set_one("mode", "shout")
    assert not not_a_choice.successful and "must be one of" in not_a_choice.reason, not_a_choice.reason
    wrong_type = set_one("rate_hz", 7)
    assert not wrong_type.successful, wrong_type.reason
    accepted = set_one("rate_hz", 100.0)
    assert accepted.successful, accepted.reason
    values = ros_client.spin_until(client.get_parameters(["rate_hz", "mode"]), 10.0).values
    assert values[0].double_value == 100.0 and values[1].string_value == "count"
    assert talker.running()
