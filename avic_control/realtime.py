"""Real-time practice for a cyclic thread, as far as Python and the OS allow (no ROS).

`prepare_cycle_thread()` is called once by the thread that runs a control cycle on the wall
clock (bridge.BridgeLoop in free-run: its own thread, or the executor's that calls tick()),
before its first cycle:
- SCHED_FIFO at `priority` for that thread when asked (priority > 0) and the OS permits it
  (root or CAP_SYS_NICE). The thread sleeps to each deadline and never busy-waits: a busy
  SCHED_FIFO thread is stalled ~50 ms a second by Linux's RT throttling
  (sched_rt_runtime_us). Threads it starts later inherit the policy. Give it to the thread
  that also runs what the cycle feeds (servo_bridge's free-run ticks on the executor's
  thread): a cycle thread of its own beside the executor that runs the chain preempts the
  interpreter lock's holder only to wait for it. The threads registered with
  `register_wakers` get the same priority: the events executor's timer thread, which fires
  the node's other timers (and the ticks themselves where no spin loop paces them:
  avic_ros.pacer) and would otherwise wait for a core behind the observers (bench/RESULTS.md,
  "Cycle thread at SCHED_FIFO");
- mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT), unless told not to: no page fault to disk in the cycle
  (ONFAULT: pages are locked as they are touched, so thread stacks are not committed whole);
- CPU affinity only to an isolated CPU (/sys/devices/system/cpu/isolated, the isolcpus=
  boot option): pinning to a CPU the scheduler still shares gains nothing;
- garbage collection out of the cycle: the heap of start-up is frozen (gc.freeze) and the
  automatic collector is off; `GcBetweenCycles.collect()` runs the generation that is due,
  as the collector would, after a cycle's work and before the thread sleeps;
- a CPU latency request when asked (cpu_latency_us >= 0, `CpuLatency`): the kernel's PM QoS
  request of /dev/cpu_dma_latency (as cyclictest makes), which keeps every CPU out of idle
  states slower to leave than that; at 0 an idle CPU polls instead of halting. Each wake-up of
  the loop (its deadline, the drives' answer) and each one it causes (a frame to the drives'
  process, a write to the recording's) then skips the idle state's exit: on the project's VM a
  send that woke a halted CPU cost ~33 us of CPU, ~21 us with the request held, and the
  composed chain ~15 % less CPU a step (bench/RESULTS.md, "Idle CPUs that poll"). The price:
  the idle CPUs run while it is held (power, heat). The request ends with close() or with the
  process (the kernel drops it when the file closes, a SIGKILL included): nothing outlives
  the run.

`intent_line()` is the line its caller logs before, saying what it is about to take and how to
run without it; `RealtimeReport.line()` the one log line after, saying which of these took effect.
"""
from __future__ import annotations

import ctypes
import gc
import os
import struct
import threading
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
ISOLATED_CPUS = "/sys/devices/system/cpu/isolated"
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"   # the kernel's PM QoS CPU latency request (cpu_latency_qos)
_WAKERS: set[int] = set()   # register_wakers


@dataclass
class RealtimeReport:
    scheduler: str          # "SCHED_FIFO 50" or why not
    memory: str             # "locked (mlockall)" or why not
    affinity: str           # "CPU 3 (isolated)" or why not
    gc: str
    cpu_idle: str = "any idle state (no CPU latency request)"   # or the request held (CpuLatency)

    def line(self) -> str:
        return (f"real time: scheduler {self.scheduler}; memory {self.memory}; affinity {self.affinity}; "
                f"gc {self.gc}; CPU idle {self.cpu_idle}")


def intent_line(priority: int, lock_memory: bool, *, fifo_off: str, lock_off: str = "",
                threads: str = "the cycle's thread", cpu_latency_us: int = -1, latency_off: str = "") -> str | None:
    """The line to log before taking SCHED_FIFO, locking memory or holding a CPU latency request,
    naming how to run without.

    :param priority: the SCHED_FIFO priority about to be asked for (0 or less: none).
    :param lock_memory: whether the process's memory is about to be locked (mlockall).
    :param fifo_off: the caller's parameter or option that turns SCHED_FIFO off ("fifo_priority:=0").
    :param lock_off: the one that turns the memory lock off.
    :param threads: which threads get SCHED_FIFO.
    :param cpu_latency_us: the CPU latency request about to be held (< 0: none), CpuLatency.
    :param latency_off: the parameter that turns it off.
    :returns: the line, or None when nothing is asked for.
    """
    taking = ([f"SCHED_FIFO {priority} (the OS permitting) for {threads}"] if priority > 0 else []) + \
        (["a memory lock (mlockall) for the whole process"] if lock_memory else []) + \
        ([f"a CPU latency request of {cpu_latency_us} us for every CPU"
          + (" (idle CPUs poll)" if cpu_latency_us == 0 else "")] if cpu_latency_us >= 0 else [])
    if not taking:
        return None
    off = ([fifo_off] if priority > 0 else []) + ([lock_off] if lock_memory and lock_off else []) + \
        ([latency_off] if cpu_latency_us >= 0 and latency_off else [])
    listed = taking[0] if len(taking) == 1 else f"{', '.join(taking[:-1])} and {taking[-1]}"
    return f"real time: taking {listed}; to run without: {', '.join(off)}"


class CpuLatency:
    """A PM QoS CPU latency request of `us` microseconds for every CPU, held from construction to
    close() (module doc); `status` says whether it is held, or why not (never raised): the file
    missing (a container without it) or refused (it is root's)."""

    def __init__(self, us: int, path: str = CPU_DMA_LATENCY):
        if us < 0:
            raise ValueError(f"a CPU latency request is >= 0 us, got {us}")
        self.us = int(us)
        self._fd: int | None = None
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
            os.write(self._fd, struct.pack("=i", self.us))   # the kernel reads a native s32
        except OSError as exc:
            self.close()
            self.status = f"any idle state (CPU latency request refused: {path}: {exc.strerror})"
            return
        self.status = f"at most {self.us} us to leave (latency request held" + (
            ", idle CPUs poll)" if self.us == 0 else ")")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """End the request (once); the kernel drops it with the file."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def parse_cpu_list(text: str) -> list[int]:
    """'1,3-5' -> [1, 3, 4, 5] (the kernel's cpu list format); '' -> []."""
    cpus: list[int] = []
    for part in filter(None, text.strip().split(",")):
        lo, _, hi = part.partition("-")
        cpus += range(int(lo), int(hi or lo) + 1)
    return cpus


def isolated_cpus(path: str = ISOLATED_CPUS) -> list[int]:
    try:
        with open(path) as f:
            return parse_cpu_list(f.read())
    except OSError:
        return []


def _lock_memory() -> str:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return "locked (mlockall, on fault)"
    return f"not locked (mlockall: {os.strerror(ctypes.get_errno())})"


def schedule_fifo(priority: int) -> str:
    """SCHED_FIFO at `priority` for the calling thread (and the threads it starts later) when
    priority > 0 and the OS permits it.

    :param priority: 1..99 asks for SCHED_FIFO at that priority; 0 or less leaves the thread
        at SCHED_OTHER.
    :returns: which took effect, for the log: "SCHED_FIFO 50", or "SCHED_OTHER (...)" with why.
        A refusal by the OS is reported here, never raised.
    """
    if priority <= 0:
        return "SCHED_OTHER (SCHED_FIFO not asked for)"
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    return f"SCHED_FIFO {priority}"


def thread_ids() -> set[int]:
    """This process's threads (Linux thread ids)."""
    return {int(tid) for tid in os.listdir("/proc/self/task")}


def register_wakers(tids) -> None:
    """Threads (Linux thread ids) that wake a cycle thread: prepare_cycle_thread gives them its
    SCHED_FIFO priority too (runtime.spin_nodes registers the executor's timer thread)."""
    _WAKERS.update(tids)


def _schedule_wakers(priority: int) -> str:
    done = 0
    for tid in sorted(_WAKERS):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except OSError:        # ended, or refused as the cycle thread was not
            _WAKERS.discard(tid)
    return f" (and the {done} thread(s) waking it)" if done else ""


def _affinity() -> str:
    cpus = sorted(set(isolated_cpus()) & os.sched_getaffinity(0))
    if not cpus:
        return "not set (no isolated CPU)"
    os.sched_setaffinity(threading.get_native_id(), {cpus[-1]})
    return f"CPU {cpus[-1]} (isolated)"


class GcBetweenCycles:
    """The collector's work moved to a point of the caller's choosing (between cycles), on the
    automatic collector's thresholds (gc.get_threshold()): generation 0 once threshold0 new
    objects are tracked, 1 after threshold1 collections of 0, 2 after threshold2 of 1. The
    automatic collector is off from here to close()."""

    def __init__(self):
        self.thresholds = gc.get_threshold()
        self.collections = 0
        self._was_enabled = gc.isenabled()
        gc.disable()

    def close(self) -> None:
        """The automatic collector back as it was (once)."""
        if self._was_enabled:
            self._was_enabled = False
            gc.enable()

    def collect(self) -> int | None:
        """Collect the generation that is due, if any; returns it (None: nothing due)."""
        counts = gc.get_count()
        if counts[0] < self.thresholds[0]:
            return None
        gen = 2 if counts[2] >= self.thresholds[2] else 1 if counts[1] >= self.thresholds[1] else 0
        gc.collect(gen)
        self.collections += 1
        return gen


def prepare_cycle_thread(priority: int = 0, lock_memory: bool = True,
                         cpu_latency_us: int = -1) -> tuple[RealtimeReport, GcBetweenCycles, CpuLatency | None]:
    """Apply what the OS permits to the calling thread and process (module docstring): call it
    once, on the cycle's thread, before the first cycle.

    :param priority: the SCHED_FIFO priority of the thread and of the `register_wakers`
        threads (0: none), as for schedule_fifo.
    :param lock_memory: lock the process's memory (mlockall); False: leave it unlocked.
    :param cpu_latency_us: hold a CPU latency request of this many us (CpuLatency); < 0: none.
    :returns: the report of what took effect (its `line()` for the log), the collector the
        caller runs between its cycles, and the latency request (None if not asked for): the
        caller closes both when its cycles end. SCHED_FIFO, the memory lock or the request
        refused by the OS is in the report, not raised.
    """
    gc.freeze()     # no collection here: a full one at the loop's start held its heartbeats back
    scheduler = schedule_fifo(priority)
    if scheduler.startswith("SCHED_FIFO"):
        scheduler += _schedule_wakers(priority)
    memory = _lock_memory() if lock_memory else "not locked (not asked for)"
    latency = CpuLatency(cpu_latency_us) if cpu_latency_us >= 0 else None
    report = RealtimeReport(scheduler=scheduler, memory=memory, affinity=_affinity(),
                            gc="frozen heap, collector off, due generations collected between cycles")
    if latency is not None:
        report.cpu_idle = latency.status
    return report, GcBetweenCycles(), latency
