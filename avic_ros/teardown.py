"""The end of a node process: what it holds released, its exit code settled, then the DDS
tear-down, bounded so that the code cannot depend on it (runtime.spin_nodes).

1. `release(nodes)`: each node that is `Releasing` closes what it holds outside ROS - the
   recording, the drives (quick stop, power off), the bus, a server, a worker thread. A failure
   there is the run's: exit code 1, one line naming the node. This step is the run's business
   and gets its own time-out in runtime (a release stuck past it ends the process with exit code
   1 and every thread's stack).
2. The exit code is final.
3. `dds_teardown(...)`: the executor, the nodes and the context are torn down on one CPU
   (`pinned_to_one_cpu`) under an `ExitDeadline` with that code: if the tear-down outlives
   DDS_TEARDOWN_S, the process prints one line and ends with the code step 2 settled.
4. `bound_interpreter_exit(code)`: the interpreter's own exit after it gets INTERPRETER_EXIT_S
   under the same kind of deadline, with the same code.

The work-arounds, each with what it works around and the test that shows it is still needed:
- `pinned_to_one_cpu`: Fast DDS 2.14's participant deletion can livelock (see there).
  bench/bench_teardown.py counts the exits that need the deadline, with and without it.
- `ExitDeadline`: that livelock, and any other hang in native code with the GIL held, cannot be
  ended from Python; the deadline fires from the C library's own threads.
  test_ros_runtime's GIL-holding tear-down shows the exit code survives it.
- `bound_interpreter_exit`: seen once in CI, an ft_sensor_driver whose run had ended well was
  still there 15 s later and the script's SIGTERM killed it (exit 143), failing the run. The
  run's handler takes a SIGTERM until the interpreter, past its atexit calls, puts the default
  handlers back: so it hung after that, in the modules' tear-down or a native destructor (where,
  not known). test_ros_runtime's probe hangs in a destructor at exit, ends with the run's code.
"""
from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import sys
from collections.abc import Iterable, Iterator
from typing import Protocol, runtime_checkable

DDS_TEARDOWN_S = 5.0  # the DDS tear-down takes < 1 s even beside two busy loops; past this the process ends
INTERPRETER_EXIT_S = 5.0  # the interpreter's exit after the run takes 0.2-0.35 s; past this the process ends
_EXIT_AFTER_LINE_S = 0.2  # between the deadline's line and the exit


@runtime_checkable
class Releasing(Protocol):
    """A node that holds something outside ROS (a file, a device, a server, a thread)."""

    def release(self) -> None:
        """Close what the node holds outside ROS: idempotent, and safe in any state."""


def release(nodes: Iterable, code: int, prog: str, failure_code: int) -> int:
    """Release every `Releasing` node, in order, each even if an earlier one failed; `code`, or
    `failure_code` if a release raised (one line on stderr per failure, naming the node)."""
    for node in nodes:
        if not isinstance(node, Releasing):
            continue
        try:
            node.release()
        except Exception as exc:  # noqa: BLE001 - every node still gets its release
            sys.stderr.write(f"{prog}: error: {node.get_name()}: releasing failed: {type(exc).__name__}: {exc}\n")
            sys.stderr.flush()
            code = failure_code
    return code


def dds_teardown(executor, nodes: Iterable, context, code: int, prog: str) -> None:
    """Tear down the executor, the nodes and the context, pinned to one CPU; past DDS_TEARDOWN_S
    the process ends with `code` (ExitDeadline)."""
    timeout_s = DDS_TEARDOWN_S
    message = f"the DDS tear-down outlived {timeout_s:g} s; ending with the run's exit code {code}"
    with ExitDeadline(timeout_s, code, prog, message), pinned_to_one_cpu():
        if executor is not None:
            # First, while the node and the context are alive: shutdown() detaches the executor's
            # callbacks from every rcl entity (remove_node only queues that for a next spin). Left to
            # the executor's destructor, it ran after context.try_shutdown(), and about one node exit
            # in 40 hung there for good: inside Fast DDS in EventHandler.__exit__ with the GIL held.
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        try:
            context.try_shutdown()
        except Exception:  # noqa: BLE001 - not initialised
            pass


def bound_interpreter_exit(code: int, prog: str) -> None:
    """Once the interpreter exits (from this atexit hook's call on), it has INTERPRETER_EXIT_S
    to end; past that the process prints one line and ends with `code` (module doc, step 4).
    Called again (another run in the same process), the latest code holds; a process that goes
    on after the run is not touched until it exits."""
    atexit.unregister(_arm_exit_deadline)
    atexit.register(_arm_exit_deadline, code, prog)


def _arm_exit_deadline(code: int, prog: str) -> None:
    ExitDeadline(INTERPRETER_EXIT_S, code, prog, f"the interpreter's exit outlived {INTERPRETER_EXIT_S:g} s; "
                 f"ending with the run's exit code {code}").__enter__()   # never cancelled


class _SigVal(ctypes.Union):
    _fields_ = [("sival_int", ctypes.c_int), ("sival_ptr", ctypes.c_void_p)]


_SIGEV_HEAD = ctypes.sizeof(_SigVal) + 2 * ctypes.sizeof(ctypes.c_int) + 2 * ctypes.sizeof(ctypes.c_void_p)


class _SigEvent(ctypes.Structure):
    """struct sigevent (Linux: 64 bytes), with the SIGEV_THREAD members of its union."""

    _fields_ = [("sigev_value", _SigVal), ("sigev_signo", ctypes.c_int), ("sigev_notify", ctypes.c_int),
                ("sigev_notify_function", ctypes.c_void_p), ("sigev_notify_attributes", ctypes.c_void_p),
                ("_pad", ctypes.c_byte * (64 - _SIGEV_HEAD))]


class _TimeSpec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _ITimerSpec(ctypes.Structure):
    _fields_ = [("it_interval", _TimeSpec), ("it_value", _TimeSpec)]


_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1


class ExitDeadline:
    """Unless cancelled within `seconds`, print `<prog>: <message>` on stderr, then end the process
    at once with exit code `code` (no clean-up, no atexit).

    Both are POSIX timers (timer_create, SIGEV_THREAD) whose notification calls the C library's
    warnx and _exit on a thread of its own: they fire while another thread holds the GIL in
    native code, where neither Python nor faulthandler (whose exit code is always 1) could
    choose the code. A context manager: armed on entry, cancelled on exit. Linux (glibc, musl).
    The two strings live in the C library's heap, never freed: an armed deadline outlives its
    object when the interpreter exits (bound_interpreter_exit).
    """

    def __init__(self, seconds: float, code: int, prog: str, message: str):
        self.seconds, self.code = seconds, code
        self._libc = ctypes.CDLL(None, use_errno=True)
        self._libc.strdup.restype = ctypes.c_void_p
        self._prog = self._libc.strdup(prog.encode())
        self._message = self._libc.strdup(message.replace("%", "%%").encode())
        self._timers: list[ctypes.c_void_p] = []
        self._name = ctypes.c_void_p.in_dll(self._libc, "program_invocation_short_name")
        self._saved_name = self._name.value

    def __enter__(self) -> ExitDeadline:
        self._name.value = self._prog   # warnx's prefix: the node's name, not python's
        sys.stdout.flush()
        sys.stderr.flush()
        self._arm(self._libc.warnx, _SigVal(sival_ptr=self._message), self.seconds)
        self._arm(self._libc._exit, _SigVal(sival_int=self.code), self.seconds + _EXIT_AFTER_LINE_S)
        return self

    def __exit__(self, *exc) -> None:
        self.cancel()

    def cancel(self) -> None:
        """Disarm both timers; the process goes on."""
        for timer in self._timers:
            self._libc.timer_delete(timer)
        self._timers.clear()
        self._name.value = self._saved_name

    def _arm(self, function, value: _SigVal, seconds: float) -> None:
        event = _SigEvent(sigev_value=value, sigev_notify=_SIGEV_THREAD,
                          sigev_notify_function=ctypes.cast(function, ctypes.c_void_p))
        timer = ctypes.c_void_p()
        if self._libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer)) != 0:
            raise OSError(ctypes.get_errno(), "timer_create failed")
        self._timers.append(timer)
        whole = int(seconds)
        spec = _ITimerSpec(it_value=_TimeSpec(whole, int((seconds - whole) * 1e9)))
        if self._libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), "timer_settime failed")


@contextlib.contextmanager
def pinned_to_one_cpu() -> Iterator[None]:
    """Run the block with every thread of the process on one CPU, then restore their CPUs (Linux;
    where the OS refuses, without it).

    For the DDS tear-down. When the last node goes, rmw_fastrtps calls Fast DDS 2.14's
    DomainParticipant::set_listener(nullptr), which waits for running discovery callbacks until
    steady_clock::max(). The libstdc++ of this build converts that deadline to system_clock and
    overflows: each wait returns at once, and the thread spins on the participant's mutex,
    letting go of it for an instant per turn. A callback that needs the mutex to finish (a peer's
    reader or writer just left), running on the other CPU, starves, and the exit hangs with the
    GIL held (gdb: set_listener against onReaderDiscovery in the callback's Sentry; how often:
    bench/RESULTS.md, "DDS tear-down livelock"). On one CPU the callback thread that the
    spinner's unlock wakes can take the free mutex before the spinner runs again. The threads
    keep their priority: a spinner at SCHED_IDLE starves beside any busy process on its CPU
    (bench/RESULTS.md, "2026-12-24: a node's exit beside two busy loops").
    """
    saved = {}
    for tid in _thread_ids():
        try:
            saved[tid] = os.sched_getaffinity(tid)
        except OSError:  # the thread ended meanwhile
            continue
    try:
        if saved:
            cpu = {min(os.sched_getaffinity(0))}
            for tid in saved:
                try:
                    os.sched_setaffinity(tid, cpu)
                except OSError:
                    pass
        yield
    finally:
        for tid, cpus in saved.items():
            try:
                os.sched_setaffinity(tid, cpus)
            except OSError:
                pass


def _thread_ids() -> list[int]:
    """The kernel ids of this process's threads (none where /proc/self/task is missing)."""
    try:
        return [int(name) for name in os.listdir("/proc/self/task")]
    except OSError:
        return []
