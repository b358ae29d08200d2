"""avic_control.realtime: what a wall-clock cycle thread gets, checked in a fresh process (it
changes the process: memory locks, the collector, the thread's scheduler)."""
import gc
import os
import subprocess
import sys

import pytest

from avic_control.realtime import (CPU_DMA_LATENCY, CpuLatency, GcBetweenCycles, intent_line, isolated_cpus,
                                   parse_cpu_list)

PROBE = r"""
import gc, os, struct, threading
from avic_control.realtime import CPU_DMA_LATENCY, prepare_cycle_thread, register_wakers
def latency_limit():   # the kernel's CPU latency limit now, every request taken together (us)
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_RDONLY)
    except OSError:
        return None
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)
out = {}
stop = threading.Event()
waker = threading.Thread(target=stop.wait); waker.start()
register_wakers({waker.native_id})          # as runtime.spin_nodes registers the executor's timer thread
def cycle_thread():
    report, collector, latency = prepare_cycle_thread(int(os.environ["PRIORITY"]), os.environ.get("LOCK", "1") == "1",
                                                      int(os.environ.get("LATENCY", "-1")))
    out["line"] = report.line()
    out["limit"] = latency_limit()
    if latency is not None:
        latency.close()
    out["policy"] = os.sched_getscheduler(threading.get_native_id())
    out["waker_policy"] = os.sched_getscheduler(waker.native_id)
    out["gc_on_in_cycle"] = gc.isenabled()
    out["frozen"] = gc.get_freeze_count()
    collector.close()
t = threading.Thread(target=cycle_thread); t.start(); t.join()
stop.set(); waker.join()
locked = [l for l in open("/proc/self/status") if l.startswith("VmLck")][0].split()[1]
print(repr({**out, "gc_on_after": gc.isenabled(), "main_policy": os.sched_getscheduler(0), "vmlck_kb": int(locked)}))
"""


def probe(priority: int, lock_memory: bool = True, cpu_latency_us: int = -1) -> dict:
    env = {**os.environ, "PRIORITY": str(priority), "LOCK": "1" if lock_memory else "0",
           "LATENCY": str(cpu_latency_us)}
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return eval(done.stdout)  # noqa: S307 - our own repr of a dict


def test_the_cycle_thread_gets_locked_memory_and_the_collector_off_and_says_so():
    got = probe(0)
    root = os.geteuid() == 0
    assert got["line"].startswith("real time: scheduler SCHED_OTHER (SCHED_FIFO not asked for); memory ")
    assert ("memory locked (mlockall, on fault)" in got["line"]) == root, got["line"]
    if root:
        assert got["vmlck_kb"] > 0       # pages touched since are locked
    assert "affinity not set (no isolated CPU)" in got["line"] or "(isolated)" in got["line"]
    assert got["policy"] == got["waker_policy"] == os.SCHED_OTHER
    assert not got["gc_on_in_cycle"] and got["frozen"] > 0
    assert got["gc_on_after"]            # close() gave the process its collector back


def test_memory_is_left_unlocked_when_asked():
    got = probe(0, lock_memory=False)
    assert "; memory not locked (not asked for); " in got["line"], got["line"]
    assert got["vmlck_kb"] == 0


def test_a_cpu_latency_request_of_0_us_is_in_force_while_it_is_held_and_says_so():
    """cpu_latency_us 0 (run_hw.sh's servo_bridge): /dev/cpu_dma_latency held, the line says so,
    and the kernel's limit (the file read back: every request taken together) is 0 meanwhile.
    (Not the POLL idle state's count: with no CPU idle, beside other work, it stays 0.)"""
    got = probe(0, lock_memory=False, cpu_latency_us=0)
    if os.geteuid() != 0 or not os.path.exists(CPU_DMA_LATENCY):
        assert got["line"].endswith(f"; CPU idle any idle state (CPU latency request refused: {CPU_DMA_LATENCY}: "
                                    + ("Permission denied)" if os.path.exists(CPU_DMA_LATENCY) else
                                       "No such file or directory)")), got["line"]
        return
    assert got["line"].endswith("; CPU idle at most 0 us to leave (latency request held, idle CPUs poll)"), got["line"]
    assert got["limit"] == 0, got


def test_a_cpu_latency_request_that_cannot_be_held_says_why_and_raises_nothing(tmp_path):
    missing = CpuLatency(0, path=str(tmp_path / "cpu_dma_latency"))
    assert not missing.held
    assert missing.status == (f"any idle state (CPU latency request refused: {tmp_path / 'cpu_dma_latency'}: "
                              "No such file or directory)")
    missing.close()
    with pytest.raises(ValueError, match=">= 0 us"):
        CpuLatency(-1)


def test_the_line_before_says_what_is_taken_and_how_to_run_without():
    """run_hw.sh took SCHED_FIFO and locked memory without saying so first."""
    assert intent_line(50, True, fifo_off="fifo_priority:=0", lock_off="lock_memory:=false") == \
        ("real time: taking SCHED_FIFO 50 (the OS permitting) for the cycle's thread and a memory lock (mlockall) "
         "for the whole process; to run without: fifo_priority:=0, lock_memory:=false")
    assert intent_line(0, True, fifo_off="fifo_priority:=0", lock_off="lock_memory:=false") == \
        "real time: taking a memory lock (mlockall) for the whole process; to run without: lock_memory:=false"
    assert intent_line(40, False, fifo_off="--fifo-priority 0", threads="every thread of the emulator") == \
        ("real time: taking SCHED_FIFO 40 (the OS permitting) for every thread of the emulator; to run without: "
         "--fifo-priority 0")
    assert intent_line(0, False, fifo_off="--fifo-priority 0") is None
    assert intent_line(50, True, fifo_off="fifo_priority:=0", lock_off="lock_memory:=false", cpu_latency_us=0,
                       latency_off="cpu_latency_us:=-1") == \
        ("real time: taking SCHED_FIFO 50 (the OS permitting) for the cycle's thread, a memory lock (mlockall) "
         "for the whole process and a CPU latency request of 0 us for every CPU (idle CPUs poll); to run without: "
         "fifo_priority:=0, lock_memory:=false, cpu_latency_us:=-1")
    assert intent_line(0, False, fifo_off="", cpu_latency_us=20, latency_off="cpu_latency_us:=-1") == \
        "real time: taking a CPU latency request of 20 us for every CPU; to run without: cpu_latency_us:=-1"


def test_sched_fifo_for_the_cycle_thread_only_when_asked():
    got = probe(20)
    if os.geteuid() != 0:
        assert "SCHED_FIFO refused" in got["line"], got["line"]
        return
    assert got["line"].startswith("real time: scheduler SCHED_FIFO 20 (and the 1 thread(s) waking it);"), got["line"]
    assert got["policy"] == got["waker_policy"] == os.SCHED_FIFO     # and the thread registered as its waker
    assert got["main_policy"] == os.SCHED_OTHER      # the thread, not the process


@pytest.mark.parametrize("text, cpus", [("", []), ("3", [3]), ("1,3-5", [1, 3, 4, 5]), ("0-1\n", [0, 1])])
def test_the_kernels_cpu_list_format(text, cpus, tmp_path):
    assert parse_cpu_list(text) == cpus
    path = tmp_path / "isolated"
    path.write_text(text)
    assert isolated_cpus(str(path)) == cpus
    assert isolated_cpus(str(tmp_path / "absent")) == []


def test_collections_between_cycles_follow_the_collectors_own_schedule():
    """Thresholds (5000, 2, 2): generation 0 once 5000 new objects are tracked, generation 1 after
    two generation-0 collections, generation 2 at the next due point after two of generation 1;
    nothing due, nothing done. (Thresholds of 10 failed in CI: a thread left by another test of
    the process tracked that many objects between two calls.)"""
    old = gc.get_threshold()
    gc.set_threshold(5000, 2, 2)
    collector = GcBetweenCycles()
    try:
        gc.collect()
        assert not gc.isenabled()
        keep, done = [], []
        for _ in range(9):
            keep += [[] for _ in range(6000)]
            done.append(collector.collect())
            done.append(collector.collect())     # right after one: nothing due
        assert done[1::2] == [None] * 9
        assert done[0::2] == [0, 0, 1, 0, 0, 1, 2, 0, 0]
        assert collector.collections == 9
    finally:
        collector.close()
        gc.set_threshold(*old)
    assert gc.isenabled()
