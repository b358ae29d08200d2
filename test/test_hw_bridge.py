"""avic_hw_bridge.bridge.Bridge without any bus: states, limits, watchdog, latched faults."""
import math

import pytest

from avic_hw_bridge.bridge import ACTIONS, STATES, TRANSITIONS, Bridge, BridgeConfig, disabled, safe
from avic_hw_bridge.drives.base import DriveFeedback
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
    lines = b.summary(overruns=2)
    assert lines[0] == "state            RUNNING: the drives followed the commands to the end"
    assert lines[1].startswith("cycles           3 (one per SYNC")
    assert lines[2].startswith("late cycles      2 (") and "deadline missed" in lines[2]
    assert lines[3].startswith("missed feedback  1 (") and "4 in a row latch a fault" in lines[3]
    assert not any(line.startswith("late cycles") for line in b.summary())   # lockstep: no deadline
    b.step(0.004, [fb(state="fault"), fb()])
    assert b.summary()[0].startswith("state            FAULT: a fault latched, the drives stopped (")
