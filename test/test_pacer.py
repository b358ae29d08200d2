"""avic_ros.pacer: callbacks paced by the spin loop keep the period's grid, skip the slots they
missed, and run only between the executor's events; rclpy_workarounds.spin_until calls them."""
import time

import pytest
from rclpy.task import Future

from avic_ros.pacer import Pacer
from avic_ros.rclpy_workarounds import spin_until


def test_a_paced_callback_is_due_a_period_from_now_and_keeps_its_grid_when_late(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    pacer, calls = Pacer(), []
    entry = pacer.every(0.001, lambda: calls.append(clock[0]))
    assert entry.due == pytest.approx(100.001)
    assert pacer.wait_s(0.1) == pytest.approx(0.001)
    clock[0] = 100.0005
    pacer.run_due()
    assert calls == []                                  # not yet due
    clock[0] = 100.0012
    pacer.run_due()
    assert calls == [100.0012] and entry.due == pytest.approx(100.002)
    assert pacer.wait_s(0.1) == pytest.approx(0.0008)
    clock[0] = 100.0047                                 # slots 100.002, .003 and .004 missed
    pacer.run_due()
    assert calls == [100.0012, 100.0047] and entry.due == pytest.approx(100.005)   # once, on the grid
    assert pacer.wait_s(0.0001) == pytest.approx(0.0001)                          # at most `longest`
    clock[0] = 100.006
    assert pacer.wait_s(0.1) == 0.0


def test_a_cancelled_callback_is_not_called_even_by_one_that_ran_before_it_in_the_same_slot(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    pacer, calls = Pacer(), []
    second = None
    pacer.every(0.01, lambda: (calls.append("first"), second.cancel()))
    second = pacer.every(0.01, lambda: calls.append("second"))
    clock[0] = 0.011
    pacer.run_due()
    assert calls == ["first"] and pacer.entries and second not in pacer.entries
    assert pacer.wait_s(1.0) == pytest.approx(0.009)
    with pytest.raises(ValueError, match="must be > 0"):
        pacer.every(0.0, lambda: None)


class _Events:
    """An executor stand-in: what spin_until asked of it, and a future completed after `ticks` calls."""

    def __init__(self, pacer, future, ticks):
        self.asked, self.pacer, self.future, self.ticks = [], pacer, future, ticks

    def spin_once(self, timeout_sec):
        self.asked.append(("once", round(timeout_sec, 3), self.pacer.driven))
        time.sleep(timeout_sec)

    def spin_until_future_complete(self, future, timeout_sec):
        self.asked.append(("until", timeout_sec, self.pacer.driven))


def test_spin_until_waits_one_event_at_a_time_until_a_paced_callback_is_due_and_calls_it():
    pacer, done = Pacer(), Future()
    ticks = []
    pacer.every(0.02, lambda: ticks.append(time.monotonic()) or (len(ticks) == 3 and done.set_result(None)))
    executor = _Events(pacer, done, 3)
    started = time.monotonic()
    spin_until(executor, done, lambda: True, 0.1, pacer)
    assert len(ticks) == 3 and ticks[-1] - started == pytest.approx(0.06, abs=0.015)
    assert all(kind == "once" and 0 <= t <= 0.02 and driven for kind, t, driven in executor.asked)
    assert not pacer.driven and pacer.entries == []     # the callbacks were the spun nodes'


def test_spin_until_without_a_paced_callback_spins_in_slices_and_drives_the_pacer_meanwhile():
    pacer = Pacer()
    executor = _Events(pacer, None, 0)
    spin_until(executor, Future(), lambda: len(executor.asked) < 2, 0.05, pacer)
    assert executor.asked == [("until", 0.05, True), ("until", 0.05, True)]
    assert not pacer.driven


def test_a_callback_that_overruns_every_period_leaves_the_executor_a_turn_each_time():
    """Seen: servo_bridge's tick waits ~0.8 of a period for feedback that no longer comes (the
    drives' process killed); overrunning every period it was always due, the executor got no
    turn, and the fault's timers never ended the run."""
    pacer, done = Pacer(), Future()
    ticks = []

    def overrun():
        ticks.append(1)
        time.sleep(0.003)               # three periods
        if len(ticks) == 5:
            done.set_result(None)

    pacer.every(0.001, overrun)
    executor = _Events(pacer, done, 0)
    spin_until(executor, done, lambda: True, 0.1, pacer)
    assert len(ticks) == 5
    assert len(executor.asked) >= 5 and all(kind == "once" for kind, _, _ in executor.asked)
    assert [t for _, t, _ in executor.asked[1:]].count(0.0) >= 4     # a turn with no wait between ticks


def test_soon_runs_after_the_turns_paced_callbacks_on_the_loops_thread_only():
    """Pacer.soon (the composed chain's deliveries after a tick): taken on the spin loop's
    thread while a paced callback runs there, called once after the due callbacks of that turn
    and before the loop waits again; refused (False: the caller posts an executor task) from
    another thread, without a paced callback, or with no loop spinning."""
    import threading

    pacer, done = Pacer(), Future()
    assert not pacer.soon(lambda: None)                 # no loop
    calls, refused = [], []

    def tick():
        calls.append("tick")
        assert pacer.soon(lambda: calls.append("soon"))
        other = threading.Thread(target=lambda: refused.append(pacer.soon(lambda: calls.append("other"))))
        other.start()
        other.join()
        if calls.count("tick") == 3:
            done.set_result(None)

    pacer.every(0.05, tick)
    executor = _Events(pacer, done, 0)
    spin_until(executor, done, lambda: True, 0.1, pacer)
    assert calls == ["tick", "soon", "tick", "soon", "tick", "soon"] and refused == [False] * 3
    waits = [t for _, t, _ in executor.asked]
    assert all(t > 0 for t in waits[1:])                # each soon ran within its turn: no extra turn
    assert not pacer.pending and pacer.thread is None
    pacer.every(0.05, tick)                             # a loop that is not driven (not spinning)
    assert not pacer.soon(lambda: None)
