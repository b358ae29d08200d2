"""avic_ros.rclpy_workarounds: the upstream behaviours its work-arounds answer (each test here
fails once rclpy or Fast DDS behaves; then the work-around it names can go), and the pieces
runtime.spin_nodes is made of."""
from __future__ import annotations

import inspect
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from avic_ros import env as ros_env

REPO_ROOT = Path(__file__).resolve().parents[1]

EVENTS_EXECUTOR_PROBE = """
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.task import Future
rclpy.init()                     # rclpy's own SIGINT/SIGTERM handlers
node = rclpy.create_node("probe")
fired = Future()
node.create_timer(0.05, lambda: fired.set_result(True))
executor = EventsExecutor()
executor.add_node(node)
print("spinning", flush=True)
executor.spin_until_future_complete(fired)
print("returned", flush=True)
"""


def test_events_executor_without_a_timeout_neither_fires_timers_nor_stops(ros_domain):
    """Why spin_until spins in slices and stop_signals installs handlers of its own: spun without
    a timeout, rclpy 7.1.6's EventsExecutor never fires a 50 ms timer, and rclpy's SIGTERM handler
    does not end the spin either (the probe is killed)."""
    probe = subprocess.Popen([sys.executable, "-c", EVENTS_EXECUTOR_PROBE], stdout=subprocess.PIPE, text=True,
                             env=dict(ros_env.ros_environment(ros_domain), PYTHONPATH=str(REPO_ROOT)))
    try:
        assert probe.stdout.readline() == "spinning\n"
        time.sleep(1.0)
        probe.send_signal(signal.SIGTERM)
        time.sleep(1.5)
        assert probe.poll() is None, "the spin returned: spin in one call, and let rclpy's handlers stop it"
    finally:
        probe.kill()
        probe.wait(10)
    assert probe.stdout.read() == ""


BUSY_SPIN_PROBE = """
import rclpy, time
from rclpy.experimental import EventsExecutor
from rclpy.task import Future
rclpy.init()
executor = EventsExecutor()
executor.add_node(rclpy.create_node("probe"))
ran = [0]
def task():                      # each posts the next: events keep coming, as a lockstep chain's
    ran[0] += 1
    if ran[0] < 200_000:
        executor.create_task(task)
executor.create_task(task)
start = time.monotonic()
executor.spin_until_future_complete(Future(), timeout_sec=0.05)
print(ran[0], round(time.monotonic() - start, 3), flush=True)
"""


def test_events_executor_spins_past_its_timeout_while_events_keep_coming(ros_domain):
    """Why the composed bus ends its pump at a stop request itself (intra_process
    IntraProcessBus.stop_requested): a 50 ms slice of spin_until_future_complete runs until the
    events stop, here 200,000 tasks that each post the next (a lockstep chain's deliveries),
    so spin_until sees no stop request between its slices."""
    probe = subprocess.run([sys.executable, "-c", BUSY_SPIN_PROBE], capture_output=True, text=True, timeout=120,
                           env=dict(ros_env.ros_environment(ros_domain), PYTHONPATH=str(REPO_ROOT)))
    assert probe.returncode == 0, probe.stderr[-2000:]
    ran, took_s = probe.stdout.split()
    assert int(ran) == 200_000, f"returned after {took_s} s with {ran} tasks run: the timeout holds now"


def test_events_executor_starts_one_thread_in_its_first_spin(ros_client):
    """Why start_timer_thread looks at the thread ids: the timer thread starts in the first spin
    and rclpy names it nowhere; when it does, register that thread instead."""
    from rclpy.experimental import EventsExecutor

    from avic_control import realtime
    from avic_ros.rclpy_workarounds import start_timer_thread

    import rclpy

    node = rclpy.create_node("timer_owner", context=ros_client.context)
    node.create_timer(1.0, lambda: None)
    executor = EventsExecutor(context=ros_client.context)
    executor.add_node(node)
    try:
        assert not [name for name in dir(executor) if "thread" in name.lower()]
        before = realtime.thread_ids()
        started = start_timer_thread(executor)
        assert len(started) == 1 and started <= realtime.thread_ids() - before
    finally:
        executor.shutdown()
        node.destroy_node()


def test_rclpy_clock_reads_the_time_only_as_a_time(ros_client):
    """Why now_ns reads the clock's handle: rclpy's Clock has now() (an rclpy Time) and no reader
    of plain nanoseconds; when it has one, use it."""
    from rclpy.clock import Clock

    from avic_ros.rclpy_workarounds import now_ns

    assert {name for name in dir(Clock) if not name.startswith("_")} == \
        {"clock_type", "create_jump_callback", "handle", "now", "sleep_for", "sleep_until"}
    clock = ros_client.node.get_clock()
    before = clock.now().nanoseconds
    assert before <= now_ns(clock) <= clock.now().nanoseconds


CALLER_PROBE = """
import inspect, os, sys
import rclpy
from rclpy.impl.rcutils_logger import CallerId
from rclpy.node import Node
looked_up = []
getmodule = inspect.getmodule
inspect.getmodule = lambda *a, **kw: looked_up.append(1) or getmodule(*a, **kw)
if sys.argv[1] == "quick":
    from avic_ros.rclpy_workarounds import quick_log_callers
    quick_log_callers()
rclpy.init(args=["probe"])
node = Node("probe")
def caller():
    return CallerId()
cid = caller()
logged = [node.get_logger().info("once", once=True) for _ in range(2)]
print(len(looked_up), cid.function_name, os.path.basename(cid.file_path), cid.line_number, logged)
node.destroy_node()
"""


def test_rclpy_logging_reads_the_callers_source(ros_domain):
    """Why quick_log_callers: rclpy's logger looks its caller up in the modules and their source
    (inspect.getmodule, at every line). When it no longer does, the work-around can go. With it,
    the caller id is the same (function, file, line) and a `once` filter still holds."""
    env = dict(ros_env.ros_environment(ros_domain), PYTHONPATH=str(REPO_ROOT))
    seen = {}
    for arm in ("rclpy", "quick"):
        done = subprocess.run([sys.executable, "-c", CALLER_PROBE, arm], capture_output=True, text=True,
                              timeout=60, env=env)
        assert done.returncode == 0, done.stderr
        looked_up, *caller = done.stdout.strip().split(maxsplit=4)
        seen[arm] = (int(looked_up), caller)
    assert seen["rclpy"][0] > 0 and seen["quick"][0] == 0, seen
    assert seen["rclpy"][1] == seen["quick"][1] == ["caller", "<string>", "15", "[True, False]"], seen


def test_rclpy_exports_no_unknown_ros_args_error():
    """Why UnknownROSArgsError comes from rclpy's C extension: rclpy.exceptions lacks it."""
    import rclpy.exceptions

    from avic_ros.rclpy_workarounds import UnknownROSArgsError

    assert not hasattr(rclpy.exceptions, "UnknownROSArgsError")
    assert issubclass(UnknownROSArgsError, Exception)


def test_rclpy_subscriptions_cannot_ignore_local_publications():
    """Why IntraProcessBus.seal destroys a composed subscriber's DDS subscription: rclpy's
    create_subscription has no ignore_local_publications, and a message carries no publisher GID
    to tell the local copies apart."""
    from rclpy.node import Node

    options = inspect.signature(Node.create_subscription).parameters
    assert "ignore_local_publications" not in options and "subscription_options" not in options


# --- the pieces of spin_nodes ------------------------------------------------------------

def test_stop_signals_records_the_first_of_sigint_and_sigterm_and_stays_installed():
    """The first: a terminal's Ctrl-C reaches every node, the script's SIGTERM after it (the
    recorder names the stop by it, runtime.stop_signal)."""
    from avic_ros.rclpy_workarounds import stop_signals

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for first, then in ((signal.SIGTERM, signal.SIGINT), (signal.SIGINT, signal.SIGTERM)):
            stop = stop_signals()
            assert stop.signum is None
            os.kill(os.getpid(), first)
            assert stop.signum == first
            os.kill(os.getpid(), then)
            assert stop.signum == first
            assert all(signal.getsignal(sig) == stop.handler for sig in previous)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _Slices:
    """An executor stand-in that counts its slices and completes `future` at the `done_at`th."""

    def __init__(self, done_at=None):
        self.slices, self.done_at = [], done_at

    def spin_until_future_complete(self, future, timeout_sec):
        self.slices.append(timeout_sec)
        if len(self.slices) == self.done_at:
            future.set_result(None)


def test_spin_until_spins_in_slices_until_the_future_or_the_stop():
    from rclpy.task import Future

    from avic_ros.rclpy_workarounds import spin_until

    executor = _Slices(done_at=3)
    spin_until(executor, Future(), lambda: True, 0.1)
    assert executor.slices == [0.1, 0.1, 0.1]
    executor = _Slices()
    spin_until(executor, Future(), lambda: len(executor.slices) < 2, 0.05)
    assert executor.slices == [0.05, 0.05]
    done = Future()
    done.set_result(None)
    executor = _Slices()
    spin_until(executor, done, lambda: True, 0.1)
    assert executor.slices == []


class _Named:
    def __init__(self, name):
        self.name = name

    def get_name(self):
        return self.name

    def callback(self):
        raise ValueError("bad value")


def _done(result):
    from rclpy.task import Future

    future = Future()
    if result is not None:
        future.set_result(result)
    return future


def test_verdict_names_what_ended_the_run(capsys):
    from avic_ros.runtime import verdict

    one, two = _Named("one"), _Named("two")
    try:
        two.callback()
    except ValueError as exc:
        raised = exc
    assert verdict([one, two], raised, _done(None), _done(None), "prog") == 1
    assert capsys.readouterr().err == "prog: error: two: a callback raised (ValueError: bad value); stopping\n"
    assert verdict([one], None, _done(("one", KeyError("k"))), _done(None), "prog") == 1
    assert "prog: error: one: a callback raised (KeyError: 'k'); stopping\n" in capsys.readouterr().err
    assert verdict([one, two], None, _done(None), _done((two, RuntimeError("lost"), None)), "prog") == 1
    assert capsys.readouterr().err == "prog: error: two: RuntimeError: lost\n"
    assert verdict([one], None, _done(None), _done((one, None, 3)), "prog") == 3
    assert verdict([one], None, _done(None), _done((one, None, True)), "prog") == 0
    assert verdict([one], None, _done(None), _done(None), "prog") == 0
    assert capsys.readouterr().err == ""


STACK_DEADLINE_PROBE = """
import time
from avic_ros.runtime import stack_deadline
with stack_deadline(5.0):
    pass
with stack_deadline(0.3):
    time.sleep(30)
"""


def test_stack_deadline_ends_a_stuck_block_with_every_threads_stack():
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-c", STACK_DEADLINE_PROBE], capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)))
    assert done.returncode == 1
    assert "Timeout (0:00:00.300000)!" in done.stderr and "line 7 in <module>" in done.stderr, done.stderr
    assert time.monotonic() - t0 < 20.0


def test_watch_stacks_prints_the_stacks_on_sigusr1_and_goes_on():
    probe = ("import os, signal\nfrom avic_ros.runtime import watch_stacks\nwatch_stacks()\n"
             "os.kill(os.getpid(), signal.SIGUSR1)\nprint('went on', flush=True)\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)))
    assert done.returncode == 0 and done.stdout == "went on\n"
    assert "Current thread" in done.stderr


def test_rclpy_time_source_subscribes_to_clock_by_itself(ros_client):
    """Why adopt_clock_subscription hands the TimeSource's /clock subscription to the delivery:
    under use_sim_time rclpy subscribes through the node's create_subscription, taking no
    delivery; when it takes one, pass the delivery's instead."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.time_source import TimeSource

    from avic_ros.rclpy_workarounds import CLOCK_DEPTH, adopt_clock_subscription

    assert list(inspect.signature(TimeSource.__init__).parameters) == ["self", "node"]
    node = rclpy.create_node("sim_time", context=ros_client.context,
                             parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        made = node._time_source._clock_sub
        assert made is not None and made.topic_name == "/clock" and made in node.subscriptions
        adopted = []
        adopt_clock_subscription(node, lambda sub, callback, depth: adopted.append((sub, callback, depth)) or "own")
        assert adopted == [(made, node._time_source.clock_callback, CLOCK_DEPTH)]
        assert node._time_source._clock_sub == "own"
        node._time_source._clock_sub = made
    finally:
        node.destroy_node()
