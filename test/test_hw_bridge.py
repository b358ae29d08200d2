"""avic_hw_bridge.bridge.Bridge without any bus: states, limits, watchdog, latched faults, the summary;
BridgeLoop on a bus whose drives answer at once, on a clock of the test's."""
import math

import pytest

from avic_hw_bridge.bridge import (ACTIONS, STATES, TRANSITIONS, Bridge, BridgeConfig, BridgeLoop, disabled,
                                   fault_check, safe)
from avic_hw_bridge.drives.base import DriveBus, DriveFeedback
from avic_hw_bridge.units import JointLimits

DT = 0.001
PERIOD_NS = 1_000_000   # DT


def fb(q=0.0, state="enabled", fresh=True, alive=True):
    return DriveFeedback(q, 0.0, 0.0, state, fresh, alive, state)


def running_bridge(n=2, **kw):
    b = Bridge(BridgeConfig([JointLimits(-1.0, 1.0, 2.0)] * n, PERIOD_NS, **kw))
    b.start(0.0)
    out = b.step(0.001, [fb(state="disabled")] * n)
    assert out.actions == ["fault_reset"] * n and b.state == "ENABLING"
    b.step(0.002, [fb()] * n)
    assert b.state == "RUNNING"
    return b


def test_tables_are_complete():
    assert set(ACTIONS) == set(STATES)
    assert all(s in STATES and t in STATES for (s, _), t in TRANSITIONS.items())


def test_holds_until_the_first_command_then_follows_rate_limited():
    b = running_bridge()
    out = b.step(0.003, [fb(0.001), fb(-0.001)])
    assert out.targets == [0.0, 0.0]            # enabled at 0: held, watchdog not armed
    assert b.set_command([0.5, -0.0005], None, 0.003)
    out = b.step(0.004, [fb(), fb()])
    assert out.targets[0] == pytest.approx(2.0 * DT)      # rate-limited at qd_max
    assert out.targets[1] == pytest.approx(-0.0005)
    assert out.velocities[0] == pytest.approx(2.0)
    assert b.counters.rate_limited == 1


def test_position_limits_clamp():
    b = running_bridge(1)
    b._targets, b._last_pos = [0.999], [0.999]
    b.set_command([5.0], None, 0.003)
    out = b.step(0.003, [fb(0.999)])
    assert out.targets == [1.0] and b.counters.clamped == 1


@pytest.mark.parametrize("q", [[0.1], [0.1, math.nan], [0.1, math.inf], "ab", None])
def test_bad_commands_refused(q):
    b = running_bridge()
    assert not b.set_command(q, None, 0.0)
    assert b.counters.rejected == 1 and b._command is None


def test_watchdog_quick_stop_latches_until_reset():
    b = running_bridge()
    b.set_command([0.0, 0.0], None, 0.003)
    b.step(0.004, [fb(), fb()])
    b.step(0.0525, [fb(), fb()])
    assert b.state == "RUNNING"
    out = b.step(0.0535, [fb(), fb()])
    assert b.state == "QUICK_STOP" and out.actions == ["quick_stop"] * 2 and b.counters.watchdog == 1
    b.set_command([0.0, 0.0], None, 0.06)           # a late command does not resume by itself
    assert b.step(0.061, [fb(state="quick_stop")] * 2).actions == ["quick_stop"] * 2
    assert safe(b, [fb(state="quick_stop")] * 2)
    ok, _ = b.reset(0.07)
    assert ok and b.state == "ENABLING"
    b.step(0.071, [fb(), fb()])
    assert b.state == "RUNNING"


def test_the_watchdog_latches_its_cause_with_why_no_command_came():
    """`QUICK_STOP: command watchdog` was all a run said when an F/T dropout left the chain
    without /wrench; the watchdog's cause is latched, with why when the loop can tell."""
    why = "nothing on /wrench after 2.160000 s: ft_sensor_driver went silent"
    asked = []
    b = running_bridge()
    b.set_command([0.0, 0.0], None, 0.003)
    b.step(0.004, [fb(), fb()], silent=lambda: asked.append(1) or why)
    b.step(0.0535, [fb(), fb()], silent=lambda: asked.append(1) or why)
    assert b.state == "QUICK_STOP" and len(asked) == 1           # asked when it fires only
    assert b.latched() == f"QUICK_STOP: command watchdog: no command for 0.050 s (command_timeout_s 0.05): {why}"
    b = running_bridge()
    b.set_command([0.0, 0.0], None, 0.003)
    b.step(0.004, [fb(), fb()])
    b.step(0.0535, [fb(), fb()])
    assert b.latched() == "QUICK_STOP: command watchdog: no command for 0.050 s (command_timeout_s 0.05)"


def test_deactivate_quick_stops_to_a_standstill_then_disables_and_a_start_enables_again():
    b = running_bridge()
    b.set_command([0.0, 0.0], None, 0.003)
    b.step(0.004, [fb(), fb()])
    assert b.deactivate(0.005) and b.state == "DISABLING"
    moving = DriveFeedback(0.0, 0.5, 0.0, "quick_stop", True, True)    # 0.5 rad/s > 1 % of qd_max 2 rad/s
    assert b.step(0.006, [fb(), fb()]).actions == ["quick_stop"] * 2       # not stopped yet
    assert b.step(0.007, [fb(state="quick_stop"), moving]).actions == ["quick_stop"] * 2
    assert b.state == "DISABLING"
    stale = fb(fresh=False)                             # drive 2 late: still OPERATION ENABLED as last seen
    assert b.step(0.0075, [fb(state="quick_stop"), stale]).actions == ["quick_stop"] * 2
    assert b.state == "DISABLING"
    out = b.step(0.008, [fb(fresh=False), fb(state="quick_stop")])   # drive 1 stopped at 0.0075
    assert b.state == "INIT" and out.actions == ["disable"] * 2
    assert b.latched() is None and b.step(1.0, [fb(state="disabled")] * 2).actions == ["disable"] * 2
    assert not b.deactivate(1.0)                          # nothing to deactivate in INIT
    b.set_command([0.1, 0.1], None, 1.0)                  # a late answer from before the start
    b.start(2.0)
    b.step(2.001, [fb(state="disabled")] * 2)
    b.step(2.002, [fb(), fb()])
    assert b.state == "RUNNING"
    b.step(2.1, [fb(), fb()])
    assert b.state == "RUNNING"                           # that command armed no watchdog


def test_a_deactivate_ends_only_on_every_live_drives_fresh_report_of_being_disabled():
    b = running_bridge()
    b.deactivate(0.003)
    b.step(0.004, [fb(state="quick_stop")] * 2)
    assert b.state == "INIT"
    assert not disabled(b, [fb(state="quick_stop")] * 2)
    assert not disabled(b, [fb(state="quick_stop", fresh=False)] * 2)           # nobody's word
    assert not disabled(b, [fb(state="disabled"), fb(state="disabled", fresh=False)])
    assert disabled(b, [fb(state="disabled"), fb(state="quick_stop", alive=False)])   # a lost drive says nothing
    assert disabled(b, [fb(state="disabled")] * 2)
    assert not disabled(running_bridge(), [fb(state="disabled")] * 2)             # not deactivated


@pytest.mark.parametrize("feedback, cause", [
    ([fb(), fb(alive=False)], "drive 2 silent"),
    ([fb(), fb(state="fault")], "drive 2 FAULT"),
    ([fb(), fb(state="quick_stop")], "drive 2 left operation enabled"),
    ([fb(0.3), fb()], "implausible"),
    ([fb(), fb(state="unknown")], "unknown state"),
])
def test_faults_latch_and_quick_stop_the_others(feedback, cause):
    b = running_bridge()
    out = b.step(0.003, [fb(), fb()])
    out = b.step(0.004, feedback)
    assert b.state == "FAULT" and cause in b.faults[0]
    assert out.actions == ["quick_stop"] * 2
    b.step(0.005, [fb(), fb()])                     # the cause went away: still latched
    assert b.state == "FAULT"
    assert b.reset(0.006)[0] and b.state == "ENABLING"


def test_stopped_is_every_live_drives_fresh_report_of_a_safe_state_since_the_latch():
    """servo_bridge ends a faulted run saying `drives quick-stopped` once Bridge.stopped(): the
    claim was made at the latch, before any drive had been told to stop."""
    b = running_bridge(3)
    assert not b.stopped()                                            # not latched
    b.step(0.003, [fb(), fb(state="fault"), fb()])
    assert b.state == "FAULT" and not b.stopped() and b.unstopped() == [1, 3]   # drive 2 faulted: safe
    b.step(0.004, [fb(state="quick_stop"), fb(state="fault"), fb(state="quick_stop", fresh=False)])
    assert b.unstopped() == [3]                                       # a late feedback is no report
    b.step(0.005, [fb(state="enabled"), fb(state="fault"), fb(state="enabled", alive=False)])
    assert b.stopped() and b.unstopped() == []                        # reported once; a lost drive says nothing
    assert b.reset(0.006)[0] and not b.stopped()
    b.step(0.007, [fb()] * 3)
    b.step(0.008, [fb(), fb(alive=False), fb()])                      # latched again: the reports start over
    assert b.state == "FAULT" and b.unstopped() == [1, 3]


def test_a_position_jump_is_judged_against_the_time_since_the_last_sample():
    """qd_max 2 rad/s, factor 5: 0.05 rad in one period is a jump no joint makes (bound 0.0101
    rad), the same 0.05 rad after a free-run cycle that came 10 periods late is not (0.1001);
    seen once at 1 kHz on a loaded machine: a false 'implausible position jump' latched FAULT."""
    b = running_bridge(1)
    b.step(0.003, [fb(0.0)])
    b.step(0.013, [fb(0.05)])                       # 10 ms since the last sample
    assert b.state == "RUNNING", b.faults
    b.step(0.014, [fb(0.10)])                       # 1 ms since the last sample
    assert b.state == "FAULT" and "drive 1 implausible position jump +0.0500 rad" in b.faults[0]


def test_missing_feedback_and_following_error():
    b = running_bridge(1, max_missed_cycles=3)
    for k in range(3):
        b.step(0.003 + k * DT, [fb(fresh=False)])
    assert b.state == "RUNNING"
    b.step(0.008, [fb(fresh=False)])
    assert b.state == "FAULT" and "feedback lost" in b.faults[0]
    b = running_bridge(1, following_error_rad=0.05)
    b._targets = [0.0]
    for k in range(1, 7):                           # drifts away at 0.01 rad per cycle
        b.step(0.002 + k * DT, [fb(0.01 * k)])
    assert b.state == "FAULT" and "following error" in b.faults[0]


def test_enable_timeout_and_persisting_cause_refaults_after_reset():
    b = Bridge(BridgeConfig([JointLimits(-1.0, 1.0, 2.0)], PERIOD_NS, enable_timeout_s=0.1))
    b.start(0.0)
    b.step(0.05, [fb(state="disabled")])
    b.step(0.2, [fb(state="disabled")])
    assert b.state == "FAULT" and "enable timeout" in b.faults[0]
    assert b.reset(0.3)[0]
    b.step(0.301, [fb(alive=False, state="disabled")])
    assert b.state == "FAULT"
    assert not Bridge(BridgeConfig([JointLimits(-1, 1, 1)], PERIOD_NS)).reset(0.0)[0]   # nothing to reset in INIT


def test_the_summary_says_what_each_counter_counts():
    """run_hw.sh printed status() as a raw dict, `missed_feedback: 3` unexplained."""
    b = running_bridge(2, max_missed_cycles=3)
    b.step(0.003, [fb(), fb(fresh=False)])
    lines = b.summary(skipped=0)
    assert lines[0] == "state            RUNNING: the drives followed the commands to the end"
    assert lines[1] == "cycles           3 at 1000 Hz (one SYNC each, the start-up and the end included)"
    assert lines[2] == ("skipped cycles   0 of 3 (0.00 %): periods in which the loop was late and sent no SYNC, "
                        "deadlines missed (the drives held their last target)")
    assert lines[3] == ("missed feedback  1 (drive answers to a SYNC not in within its cycle, summed over the drives: "
                        "no joint state published for that SYNC; 4 in a row from one drive latch a fault)")
    assert lines[5] == "watchdog trips   0 (quick stops: no command for command_timeout_s 0.05 s)"
    assert lines[6] == "faults           0 latched (the watchdog's included), 0 reset"
    assert len(lines) == 7 and not any(line.startswith("warning:") for line in lines)   # nothing skipped
    assert b.summary()[2] == ("skipped cycles   none: lockstep, each cycle waits for the chain's answer "
                              "(no deadline)")


def test_the_summary_warns_when_more_than_one_percent_of_the_cycles_were_skipped():
    b = running_bridge(1)
    for k in range(97):
        b.step(0.003 + k * DT, [fb()])
    assert b.counters.cycles == 99
    assert not any(line.startswith("warning:") for line in b.summary(skipped=1))   # 1 of 100: 1 %, not more
    lines = b.summary(skipped=2)                                                   # 2 of 101: 1.98 %
    assert lines[2].startswith("skipped cycles   2 of 101 (1.98 %): ")
    assert lines[-1] == ("warning: 2.0 % of the cycles were skipped (more than 1 %): the control loop did not keep "
                         "its rate; check the machine's load, that SCHED_FIFO took effect (the 'real time:' line of "
                         "the log), or a lower rate")


def test_the_summary_names_each_latched_fault_with_what_to_check():
    b = running_bridge(2)
    emcy = "FAULT sw=0x0218, last node 2: EMCY 0x8611 following error (register 0x21: generic, device profile)"
    b.step(0.003, [fb(), DriveFeedback(0.0, 0.0, 0.0, "fault", True, True, emcy)])
    lines = b.summary()
    assert lines[0] == "state            FAULT: a fault latched, the drives were stopped (the causes below)"
    assert lines[-3] == "faults           1 latched (the watchdog's included), 0 reset; 1 cause(s) below"
    assert lines[-2] == f"fault            drive 2 FAULT ({emcy})"
    assert lines[-1] == ("  check          a blocked or overloaded joint, the drive's gains; following_error_rad "
                         "is the limit")
    assert fault_check("command watchdog: no command for 0.051 s (command_timeout_s 0.05): impedance_controller "
                       "went silent").startswith("the node it names")
    assert fault_check("drive 1 silent (heartbeat lost)").startswith("the drive's power, its CAN cable")
    assert fault_check("something new") == ""


def test_the_first_cycle_after_start_misses_no_feedback():
    """It answers no SYNC (none has gone out): run_hw.sh's every run ended `missed feedback 3`."""
    b = Bridge(BridgeConfig([JointLimits(-1.0, 1.0, 2.0)] * 3, PERIOD_NS))
    b.start(0.0)
    b.step(0.0, [fb(fresh=False, state="unknown")] * 3)   # BridgeLoop's blank feedback before any SYNC
    assert b.counters.missed_feedback == 0
    b.step(0.001, [fb(fresh=False, state="unknown")] * 3)  # the first SYNC unanswered: missed
    assert b.counters.missed_feedback == 3

class AnsweringBus(DriveBus):
    """A drive bus whose drives answer every SYNC at once, enabled (no CAN at all)."""

    profile = "answering"

    def __init__(self, n):
        self.n = n
        self.reception = None

    @classmethod
    def open(cls, cfg, can_bus):
        raise NotImplementedError

    def configure(self):
        pass

    def send(self, targets_rad, velocities_rad_s, actions):
        pass

    def wait_feedback(self, timeout_s):
        return True

    def feedback(self, now):
        return [fb() for _ in range(self.n)]

    def pop_events(self):
        return []

    def bus_off(self):
        return False

    def diagnostics(self):
        return {}

    def close(self):
        pass

    def receive_on_cycle(self, on):
        pass

    def poll(self):
        pass

    def shutdown(self):
        pass


def test_a_tick_grid_counts_each_slot_with_no_tick_once_and_never_counts_back():
    """TickGrid (servo_bridge's skipped cycles, plant_sim's periods_skipped): the slots of the
    period's grid from the first tick that had no tick; a late tick's slots are counted once, an
    early one (jitter) takes none back."""
    from avic_control.timebase import TickGrid

    grid = TickGrid(0.001)
    assert [grid.tick(10.0 + t) for t in (0.0, 0.001, 0.002, 0.0051, 0.006, 0.0069, 0.0072)] == [0, 0, 0, 2, 2, 2, 2]
    assert grid.tick(10.0104) == 3   # slot 10 is the 8th tick's: 10 - 7 ticks before it
    early = TickGrid(0.001)
    assert [early.tick(5.0 + t) for t in (0.0, 0.0004, 0.0009, 0.0031)] == [0, 0, 0, 0]
    later = TickGrid(0.001, skipped=4)   # a cycle that skipped 4 before this grid
    assert [later.tick(7.0 + t) for t in (0.0, 0.0021, 0.003)] == [4, 5, 5]


@pytest.mark.parametrize("gaps, overruns, skipped", [
    ((0.0, 1.0, 1.0, 3.1, 1.0, 1.6, 1.0), 2, 3),   # 3.1 periods after the last: 2 skipped; 1.6: 1
    ((0.0,) + (1.4,) * 9, 0, 4),                    # late one after another: 14 slots in 12.6 periods, 10 ticks
])
def test_free_run_ticks_count_the_periods_of_the_grid_they_skipped(monkeypatch, gaps, overruns, skipped):
    """The timer that ticks the free-run cycle does not make up the ticks it missed: the periods
    of the grid from the first tick that had none are skipped (LoopStats.skipped), as the
    recording's stamps show them (series' cycles_skipped); a tick more than 1.5 periods after
    the last is an overrun."""
    import gc
    import time as real_time
    from types import SimpleNamespace

    import avic_hw_bridge.bridge as bridge_module

    clock = [100.0]
    monkeypatch.setattr(bridge_module, "time", SimpleNamespace(monotonic=lambda: clock[0], time_ns=real_time.time_ns,
                                                               sleep=real_time.sleep))
    loop = BridgeLoop(Bridge(BridgeConfig([JointLimits(-1.0, 1.0, 2.0)], PERIOD_NS)), AnsweringBus(1),
                      fifo_priority=0, lock_memory=False)
    try:
        loop.start(thread=False)
        assert loop.realtime.memory == "not locked (not asked for)"
        for gap in gaps:   # periods since the tick before
            clock[0] += gap * DT
            loop.tick()
        assert loop.failed is None and loop.bridge.counters.cycles == len(gaps)
        assert (loop.stats.overruns, loop.stats.skipped) == (overruns, skipped)
        total = len(gaps) + skipped
        assert loop.bridge.summary(loop.stats.skipped)[2].startswith(
            f"skipped cycles   {skipped} of {total} ({100 * skipped / total:.2f} %): ")
    finally:
        loop.stop()
        gc.unfreeze()
