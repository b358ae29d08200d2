"""Every work-around of rclpy 7.1.6 (Jazzy) and Fast DDS 2.14 behaviour in the node kit: the
code here, or, for the exit path, in teardown.py (pure, no rclpy import). Each entry names the
upstream behaviour, what avic does instead, and the test that fails once upstream is fixed (or,
where the behaviour is a race, the test that fails when the work-around goes): when that test
says so, the work-around can go.

Here:
- `spin_until`: EventsExecutor.spin_until_future_complete() without a timeout never fires a
  timer and keeps a core busy; we spin in slices with a timeout.
  test_rclpy_workarounds.py::test_events_executor_without_a_timeout_neither_fires_timers_nor_stops
  A slice does not end at its timeout while events keep coming (a task that posts the next: a
  composed lockstep chain's deliveries), so the composed bus ends its pump at a stop request
  itself (intra_process.IntraProcessBus.stop_requested).
  test_rclpy_workarounds.py::test_events_executor_spins_past_its_timeout_while_events_keep_coming
- `stop_signals`: rclpy's SIGINT/SIGTERM handlers shut the context down but do not wake the
  EventsExecutor: a node with no pending work spins on. We install Python handlers of our own
  (rclpy's not at all, SignalHandlerOptions.NO) that `spin_until`'s slices see.
  test_rclpy_workarounds.py::test_events_executor_without_a_timeout_neither_fires_timers_nor_stops
- `start_timer_thread`: the EventsExecutor starts its timer thread in its first spin and names
  it nowhere; we find it by the thread ids before and after (realtime.register_wakers raises it
  to the cycle's priority). test_rclpy_workarounds.py::test_events_executor_starts_one_thread_in_its_first_spin
- `now_ns`: rclpy's Clock reads the time only as an rclpy Time (~2 us, at every message); we
  read the clock's `handle` (the C clock) directly.
  test_rclpy_workarounds.py::test_rclpy_clock_reads_the_time_only_as_a_time
- `adopt_clock_subscription`: under use_sim_time rclpy's TimeSource subscribes the node to
  /clock through rclpy's own create_subscription, with no way to pass a delivery: the node's
  delivery takes that subscription over (a composed node hears /clock in-process; its DDS copy
  goes in IntraProcessBus.seal). test_rclpy_workarounds.py::test_rclpy_time_source_subscribes_to_clock_by_itself
- `UnknownROSArgsError`: rclpy.init raises it for an unknown ROS argument, but only its C
  extension (rclpy.impl) has the class. test_rclpy_workarounds.py::test_rclpy_exports_no_unknown_ros_args_error
- `quick_log_callers`: rclpy's logger finds each log call's caller with inspect.getframeinfo,
  five times a call, each reading the caller's source and walking sys.modules (inspect.getmodule),
  and os.path.realpath of each frame's file (a stat a path component): 0.22-0.36 ms of CPU a
  line beside control_chain's modules (bench/bench_log_line.py); servo_bridge's progress line,
  once a second on the cycle's thread, took 0.65 ms. We give rclpy's logger module a
  getframeinfo that reads the frame alone and a caller search that compares the frames' file
  names with rclpy's two logging files: the same caller id (function, file, line: the once/throttle filters' key).
  test_rclpy_workarounds.py::test_rclpy_logging_reads_the_callers_source
- `refusal`, `answer_refusals_first`: rclpy's lifecycle node raises RCLError on a transition
  the current state lacks, where rclcpp refuses (lifecycle.AvicLifecycleNode asks first).
  test_hw_lifecycle.py::test_rclpy_still_raises_on_a_transition_the_state_lacks

Elsewhere, named here:
- teardown.pinned_to_one_cpu: Fast DDS 2.14's participant deletion livelocks across two CPUs
  (see there). bench/bench_teardown.py counts the exits that need the deadline with and without it.
- teardown.ExitDeadline: that livelock, and any hang in native code with the GIL held, cannot be
  ended from Python. test_ros_runtime.py::test_a_dds_tear_down_stuck_with_the_gil_held_ends_with_the_runs_exit_code
- teardown.dds_teardown's executor.shutdown() first: left to the executor's destructor, after
  context.try_shutdown(), about one exit in 40 hung in Fast DDS. bench/bench_teardown.py
- intra_process.IntraProcessBus.seal: rclpy has neither ignore_local_publications nor the
  publisher's GID, so a composed subscriber's DDS copy of a local topic is destroyed.
  test_rclpy_workarounds.py::test_rclpy_subscriptions_cannot_ignore_local_publications
- lifecycle.LifecycleClient: rmw_fastrtps sends a service response after waiting at most 100 ms
  for the server to match the client's response reader (ros2/rmw_fastrtps#390, #467); later than
  that the response is lost and the call never completes. Under load a fresh client's first
  get_state went unanswered for 30 s. The client asks get_state again every GET_RESEND_S (it is
  idempotent) and, before a target's first change_state (not idempotent, never resent), has it
  answer one: both of a target's clients are made together. A race: test_hw_lifecycle.py (each test's first get_state of a fresh node) shows the
  work-around holds, not the upstream behaviour.
- the `started`/`ready_sent` guards of plant_sim.try_start, servo_bridge.try_start and
  recorder, and live_view.check_ready's is_canceled(): under the EventsExecutor a cancelled
  timer's queued event still calls back. test_node_start.py (each start callback run twice;
  live_view's: none, a second /live_view/ready true would be harmless)
"""
from __future__ import annotations

import inspect
import signal
import threading
from collections.abc import Callable

import rclpy.logging
from rclpy.impl import rcutils_logger
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode
from rclpy.task import Future

from avic_control import realtime
from avic_ros.pacer import Pacer

UnknownROSArgsError = _rclpy.UnknownROSArgsError
"""What rclpy.init raises for an unknown ROS argument (`--ros-args --help`)."""


def spin_until(executor, future: Future, go_on: Callable[[], bool], poll_s: float, pacer: Pacer | None = None) -> None:
    """Spin `executor` until `future` is done or go_on() is false, looking at both at least
    every poll_s (the slices in which a signal handler runs, and the EventsExecutor fires timers).
    With a `pacer`, its callbacks are called when due (pacer module doc), and after them what its
    soon() took: while one is asked for, the loop waits for one event at a time, at most until
    the next is due, and gives the executor that turn even when one is due already (a callback
    that overruns every period must not starve the timers and the deliveries)."""
    if pacer is not None:
        pacer.driven, pacer.thread = True, threading.get_ident()
    try:
        while go_on() and not future.done():
            if pacer is None or not (pacer.entries or pacer.pending):
                executor.spin_until_future_complete(future, timeout_sec=poll_s)
                continue
            executor.spin_once(timeout_sec=pacer.wait_s(poll_s))
            pacer.run_due()
    finally:
        if pacer is not None:   # its callbacks are the spun nodes'
            pacer.driven, pacer.thread = False, None
            pacer.entries.clear()
            pacer.pending.clear()


class StopRequest:
    """Set by the handlers of `stop_signals`. A handler only records the signal, the first one (a
    Ctrl-C's SIGINT, not the script's SIGTERM after it): it runs in the main thread between two
    bytecodes, possibly inside a callback, so it takes no lock."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def handler(self, signum, frame) -> None:  # noqa: ARG002 - signal handler signature
        if self.signum is None:
            self.signum = signum


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_signals() -> StopRequest:
    """A StopRequest whose handler is now SIGINT's and SIGTERM's. They stay installed: a caller
    that goes on after the run puts its own back (replayer.replay)."""
    stop = StopRequest()
    for sig in STOP_SIGNALS:
        signal.signal(sig, stop.handler)
    return stop


def start_timer_thread(executor) -> set[int]:
    """Spin `executor` once without waiting, which starts the EventsExecutor's timer thread, and
    register the threads that started meanwhile as realtime wakers; their kernel ids."""
    before = realtime.thread_ids()
    executor.spin_once(timeout_sec=0)
    started = realtime.thread_ids() - before
    realtime.register_wakers(started)
    return started


class _FrameOnly:
    """The part of `inspect` that rclpy's logger uses (rcutils_logger: currentframe, getframeinfo),
    with getframeinfo reading the frame alone: filename is its code's co_filename."""

    currentframe = staticmethod(inspect.currentframe)

    @staticmethod
    def getframeinfo(frame) -> inspect.Traceback:
        return inspect.Traceback(frame.f_code.co_filename, frame.f_lineno, frame.f_code.co_name, None, None)


_RCLPY_LOGGING = frozenset({rcutils_logger.__file__, rclpy.logging.__file__})
"""The files of rclpy's own logging frames, as their code objects name them."""


def _find_caller(frame):
    """rcutils_logger._find_caller's answer, the first frame outside rclpy's logging, by name."""
    while frame.f_code.co_filename in _RCLPY_LOGGING:
        frame = frame.f_back
    return frame


def quick_log_callers() -> None:
    """rclpy's loggers find their callers from the frames alone, this process from now on (module
    doc); idempotent."""
    rcutils_logger.inspect = _FrameOnly
    rcutils_logger._find_caller = _find_caller


def now_ns(clock) -> int:
    """clock.now().nanoseconds without building an rclpy Time."""
    with clock.handle:
        return clock.handle.get_now().nanoseconds


CLOCK_DEPTH = 1
"""The depth of the TimeSource's /clock subscription (rclpy's QoSProfile there)."""


def adopt_clock_subscription(node, adopt) -> None:
    """Hand the /clock subscription that rclpy's TimeSource made for `node` (use_sim_time), if
    any, to adopt(subscription, callback, depth), and keep what it returns as the TimeSource's."""
    source = node._time_source
    if source._clock_sub is not None:
        source._clock_sub = adopt(source._clock_sub, source.clock_callback, CLOCK_DEPTH)


def refusal(state: str, available, transition: int | str) -> str | None:
    """None if `transition` (an id, or a label as ChangeState may carry one) leaves `state` by
    one of `available` (rcl's available_transitions rows: id, label, ...); else why not."""
    rows = [(row[0], row[1]) for row in available]
    if any(transition == (label if isinstance(transition, str) else tid) for tid, label in rows):
        return None
    valid = ", ".join(dict.fromkeys(label for _, label in rows)) or "none"
    return f"not a transition from {state} (valid: {valid})"


def answer_refusals_first(node: LifecycleNode, refused) -> None:
    """Make `node`'s ChangeState server (rclpy's) answer success=false, without calling its own
    handler, to a request for which refused(label or id) is true."""
    service = node._service_change_state
    answer = service.callback

    def change_state(request, response):
        if refused(request.transition.label or request.transition.id):
            response.success = False
            return response
        return answer(request, response)

    service.callback = change_state
