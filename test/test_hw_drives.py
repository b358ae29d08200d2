"""Bridge + emulated drives on python-can's virtual bus (one process): enable, CSP tracking,
watchdog, reset, and every injectable fault ending in a safe, reported state. Both profiles."""
import math
import subprocess
import sys
import time

import pytest

from avic_hw_bridge.bridge import safe
from avic_hw_bridge.rig import EmulatedRig

PROFILES = ["epos4", "myrio"]


@pytest.fixture(params=PROFILES)
def rig(request):
    with EmulatedRig(request.param) as r:
        assert r.wait_running(2.0), (r.bridge.status(), r.events, len(r.states))
        yield r


def test_enable_sequence_reaches_operation_enabled(rig):
    assert all(f.state == "enabled" for f in rig.feedback())
    if rig.cfg.profile == "epos4":
        assert {n.state for n in rig.hw.bus.nodes} == {"OPERATION ENABLED"}
        assert {d.dev.state for d in rig.emulator.drives} == {"OPERATION ENABLED"}
        assert all(n.nmt.state == "OPERATIONAL" for n in rig.hw.bus.nodes)
    # the arm did not move while being enabled (targets = measured position)
    from avic_control.build import initial_configuration

    q_start = initial_configuration(rig.scenario)
    assert max(abs(a - b) for a, b in zip(rig.states[-1][1], q_start)) < 1e-3


def test_csp_tracking_of_a_joint_sine(rig):
    amplitude, w = 0.05, 2 * math.pi * 2.0
    rig.follow(lambda t, q0: [q0[0] + amplitude * math.sin(w * t), q0[1] - amplitude * math.sin(w * t), q0[2]])
    time.sleep(0.6)
    rig.stop_following()
    assert rig.bridge.state == "RUNNING", rig.bridge.status()
    # tracking: the measured joint follows the (sent) target within a small lag error
    arm = rig.emulator.arm
    err = abs(float(arm.plant.q[0]) - arm.demand(0))
    assert err < 0.02, err
    moved = [s[1][0] for s in rig.states[-300:]]
    assert max(moved) - min(moved) > 1.5 * amplitude         # it really moved
    assert rig.bridge.counters.commands > 300


def test_watchdog_quick_stops_and_reset_resumes(rig):
    rig.follow(lambda t, q0: q0)
    time.sleep(0.1)
    rig.stop_following()
    assert rig.wait_state("QUICK_STOP", 1.0)
    assert rig.wait_for(lambda: all(f.state == "quick_stop" for f in rig.feedback()), 1.0), rig.feedback()
    assert safe(rig.bridge, rig.feedback())
    assert any("no command" in m for _, m in rig.events)
    ok, message = rig.loop.reset()
    assert ok, message
    assert rig.wait_state("RUNNING", 2.0), rig.bridge.status()


FAULTS = [("emcy", {}), ("heartbeat_loss", {}), ("truncated", {"count": 30}), ("corrupt", {"count": 30}),
          ("following_error", {"offset_rad": 0.5}), ("bus_error", {"count": 5})]


BAD_INJECTS = [
    ("epos4", "emcy@nan", "SECONDS must be a finite number >= 0 before the end of the run at 10 s, got 'nan'"),
    ("epos4", "emcy@12", "SECONDS must be a finite number >= 0 before the end of the run at 10 s, got '12'"),
    ("epos4", "emcy", "expected KIND@SECONDS[:joint=J,key=value,...]"),
    ("epos4", "emcy@1:joint=0", "joint must be 1..3, one of the 3 drives, got 0"),
    ("epos4", "emcy@1:joint=9", "joint must be 1..3, one of the 3 drives, got 9"),
    ("epos4", "emcy@1:bogus=1", "emcy (epos4) takes joint, code, register, not bogus"),
    ("epos4", "truncated@1:count=1.5", "count must be an integer >= 1, got 1.5"),
    ("epos4", "ft_status@1:status=0", "status must be a status word 0x00000001..0xFFFFFFFF, got 0"),
    ("myrio", "emcy@1:code=0x2310", "emcy (myrio) takes joint, fault_code, not code"),
    ("epos4", "jam@1", "unknown fault 'jam': one of emcy, heartbeat_loss, bus_error, truncated, corrupt, "
                       "following_error, device_type, identity, error_history, pdo_mapping, heartbeat_silent, "
                       "encoder_offset, ft_dropout, ft_status, ft_garbage"),
]


@pytest.mark.parametrize("profile, inject, message", BAD_INJECTS, ids=[b[1] for b in BAD_INJECTS])
def test_drive_emulator_refuses_a_bad_inject_before_it_starts(capsys, profile, inject, message):
    """`@nan` never injected (exit 0), joint=0 faulted drive 3, joint=9 raised mid-run, unknown keys
    were ignored. Now: one line, exit 2, before the bus is opened (nothing on stdout: no READY)."""
    from avic_hw_bridge.nodes import drive_emulator

    argv = ["--profile", profile, "--inject", inject, "--netft-port", "0", "--port", "0", "--duration", "0.5"]
    assert drive_emulator.main(argv) == 2
    captured = capsys.readouterr()
    assert (captured.out, captured.err) == ("", f"drive_emulator: error: --inject {inject!r}: {message}\n")


def test_inject_values_are_numbers_as_typed_and_check_inject_starts_nothing(capsys):
    from avic_hw_bridge.nodes.drive_emulator import main, parse_inject

    assert parse_inject("ft_dropout@.5:seconds=2e-1", "epos4", 3, 10.0) == ("ft_dropout", 0.5, 0, {"seconds": 0.2})
    assert parse_inject("emcy@1e-2:joint=3,code=0x8611", "epos4", 3, 10.0) == ("emcy", 0.01, 2, {"code": 0x8611})
    assert parse_inject("emcy@0:fault_code=3", "myrio", 3, 10.0) == ("emcy", 0.0, 0, {"fault_code": 3})
    # a run longer than the scenario's duration_s (run_hw.sh --duration) takes a later fault
    assert main(["--check-inject", "--run-duration", "12", "--inject", "heartbeat_loss@11:joint=2"]) == 0
    assert capsys.readouterr() == ("", "")


@pytest.mark.parametrize("kind, kw", FAULTS, ids=[f[0] for f in FAULTS])
def test_injected_fault_ends_safe_and_reported(rig, kind, kw):
    rig.follow(lambda t, q0: q0)
    time.sleep(0.05)
    rig.emulator.inject(kind, 1, **kw)
    if kind == "bus_error":
        # error frames alone are counted, not a fault; a bus-off state would be
        assert rig.wait_for(lambda: rig.hw.bus.diagnostics()["error_frames"] >= 5, 1.0)
        assert rig.bridge.state == "RUNNING"
        return
    assert rig.wait_state("FAULT", 2.0), (kind, rig.bridge.status(), rig.events[-5:])
    rig.stop_following()
    assert rig.wait_for(lambda: safe(rig.bridge, rig.feedback()), 1.0), rig.feedback()
    assert any(level == "error" for level, _ in rig.events)
    assert "drive 2" in rig.bridge.status()["faults"], rig.bridge.status()
    if kind == "emcy" and rig.cfg.profile == "epos4":
        assert any("EMCY 0x2310 overcurrent" in m for _, m in rig.events), rig.events
    if kind == "following_error" and rig.cfg.profile == "epos4":
        assert rig.wait_for(lambda: any("0x8611 following error" in m for _, m in rig.events), 1.0), rig.events
    time.sleep(0.05)
    assert rig.bridge.state == "FAULT"                        # latched


def test_single_bad_frames_are_rejected_counted_and_ridden_through(rig):
    rig.follow(lambda t, q0: q0)
    time.sleep(0.05)
    rig.emulator.inject("truncated", 1, count=2)
    rig.emulator.inject("corrupt", 0, count=1)
    time.sleep(0.1)
    diag = rig.hw.bus.diagnostics()
    if rig.cfg.profile == "myrio":
        assert diag["rejected_length"] == 2 and diag["rejected_crc"] == 1, diag
        assert rig.bridge.state == "RUNNING", rig.bridge.status()
    else:
        # CANopen has no CRC above CAN's own: a same-length corrupt TPDO that the bridge reads is
        # caught by the plausibility checks (state, position jump) and faults; truncated ones are
        # counted. A TPDO that comes in after the cycle's feedback deadline is a missed cycle and
        # is overwritten by the next SYNC's before it is read (1 run in 40 under two busy loops):
        # then the next corrupt one is injected.
        assert diag["rx_invalid"] == 2, diag
        missed = [rig.bridge.status()["missed_feedback"]]
        while rig.bridge.state != "FAULT" and len(missed) < 5:
            rig.emulator.inject("corrupt", 0, count=1)
            rig.wait_state("FAULT", 0.1)
            missed.append(rig.bridge.status()["missed_feedback"])
        assert rig.bridge.state == "FAULT" and "drive 1" in rig.bridge.status()["faults"], missed
        assert len(missed) == 1 or missed[-2] > 0, f"a corrupt TPDO went unread with no missed cycle: {missed}"


def test_a_full_collection_during_the_loop_does_not_scan_the_heap_it_started_with():
    """A full garbage collection holds the GIL while it scans every tracked object; one that came
    due in the 1 kHz loop after a long test session took 142 ms and the watchdog quick-stopped the
    myRIO drives. The loop starts on a collected, frozen heap: the same full collection, forced
    while it runs, costs a fraction of what it costs before (ratio in one run, not a time)."""
    import gc

    heap = [{"k": [i]} for i in range(1_000_000)]            # what a long session has alive
    t0 = time.perf_counter()
    gc.collect()
    before = time.perf_counter() - t0
    with EmulatedRig("myrio") as rig:
        assert rig.wait_running(2.0), (rig.bridge.status(), len(rig.states))
        rig.follow(lambda t, q0: q0)
        time.sleep(0.05)
        t0 = time.perf_counter()
        gc.collect()
        during = time.perf_counter() - t0
        time.sleep(0.05)
        rig.stop_following()
        assert rig.bridge.state == "RUNNING", rig.bridge.status()
    assert gc.get_freeze_count() == 0                         # close() gave the heap back to the collector
    assert during < before / 5, (during, before)
    del heap


def test_the_heap_is_collected_and_frozen_before_the_bus_listens(monkeypatch):
    """Collected when the loop started (the fix above, first version), a 0.5 s collection held
    back the heartbeats already on the bus, and the first cycle found the drives silent for
    0.1 s: 'drive 2 silent (heartbeat lost)' in CI, 1 rig start in 4 on a 2-million-object heap.
    Hardware collects and freezes before it opens the bus, so the consumer starts after it."""
    import gc

    from avic_hw_bridge import hardware

    frozen_at_open = []
    real = hardware.drive_bus_class

    def spying(profile):
        bus_class = real(profile)

        class Spy:
            @staticmethod
            def open(*args, **kw):
                frozen_at_open.append(gc.get_freeze_count())
                return bus_class.open(*args, **kw)
        return Spy

    monkeypatch.setattr(hardware, "drive_bus_class", spying)
    with EmulatedRig("epos4") as rig:
        assert rig.wait_state("RUNNING", 2.0), rig.bridge.status()
    assert frozen_at_open and frozen_at_open[0] > 0


def test_lockstep_step_unanswered_after_max_resends_ends_the_loop_naming_the_silent_node():
    """Observed: a lockstep step that is never answered did not end servo_bridge's loop (it went
    on without the command after a few resends). Now the loop ends after max_resends resends
    with the reason: here the controller answers no more from 50 ms on."""
    from avic_ros.lockstep import StepUnanswered

    ms = 1_000_000
    with EmulatedRig("epos4", timing="lockstep", start=False, loop_kw={"resend_timeout_s": 0.02, "max_resends": 5}) as rig:
        loop, answers = rig.loop, rig.loop.answers

        def upstream(ns, q, qd, effort):    # the graph: every step answered until 50 ms
            rig.states.append((ns, q, qd, effort))
            answers.saw("/wrench", ns)
            if ns < 50 * ms and ns > loop.command_ns:
                answers.saw("/commanded_pose", ns)
                answers.saw("/joint_command", ns)
                loop.set_command(ns, q, None)

        loop.on_state = upstream
        loop.start()
        assert rig.wait_for(lambda: loop.failed is not None, 5.0), (loop.k, rig.bridge.status())
        assert isinstance(loop.failed, StepUnanswered)
        reason = ("step 50 (0.050000 s) unanswered after 5 resends (0.1 s): no /commanded_pose stamped 0.050000 s "
                  "after the /wrench (newest 0.049000 s): impedance_controller went silent")
        assert str(loop.failed) == reason and ("error", reason) in rig.events
        assert [s[0] for s in rig.states].count(50 * ms) == 6      # sent once, resent 5 times
        assert loop.k == 51 and not loop.completed.is_set()


def _answer_every_step(rig, until_ns=None) -> None:
    """The graph for a lockstep rig: every joint state answered by its command (up to until_ns)."""
    loop = rig.loop

    def upstream(ns, q, qd, effort):
        rig.states.append((ns, q, qd, effort))
        if ns > loop.command_ns and (until_ns is None or ns < until_ns):
            loop.set_command(ns, q, None)

    loop.on_state = upstream


LOST = [("epos4", "truncated", r"drive 2 TPDO1 0x182 of 3 bytes rejected \(6 expected\)"),
        ("myrio", "truncated", r"drive 2 feedback frame rejected \(id 0x131: 5 bytes, need 8\)"),
        ("myrio", "corrupt", r"drive 2 feedback frame rejected \(id 0x131: bad CRC\)"),
        ("epos4", "heartbeat_loss", r"drive 2 silent \(nothing from node 2 for 0\.\d\d s\)"),
        ("myrio", "heartbeat_loss", r"drive 2 silent \(nothing from joint 2 for 0\.\d\d s\)")]


@pytest.mark.parametrize("profile, kind, why", LOST, ids=[f"{p}-{k}" for p, k, _ in LOST])
def test_a_lockstep_step_whose_feedback_is_lost_faults_at_once_naming_the_step_the_drive_and_why(profile, kind, why):
    """Observed: `run_hw.sh flat --emulate --inject truncated@1` ran to its end with step 0.178 s
    missing on every topic (the plant had stepped on the SYNC, so the loop went on without the
    step) and `avic analyze` blamed the recorder. A lockstep step whose feedback is lost now
    latches FAULT in the next cycle, naming that step, the drive and what the bus saw; the drives
    are quick-stopped."""
    import re

    ms = 1_000_000
    with EmulatedRig(profile, timing="lockstep", start=False) as rig:
        _answer_every_step(rig)
        rig.loop.start()
        assert rig.wait_for(lambda: rig.bridge.state == "RUNNING" and len(rig.states) > 20, 5.0), rig.bridge.status()
        rig.emulator.inject(kind, 1)
        assert rig.wait_state("FAULT", 3.0), (rig.bridge.status(), rig.events[-5:])
        cause = rig.bridge.faults[0]
        named = re.fullmatch(why + r": no feedback of step (\d+) \((\d+\.\d{6}) s\)", cause)
        assert named, cause
        k = int(named.group(1))
        assert named.group(2) == f"{k / 1000:.6f}"
        stamps = [ns for ns, *_ in rig.states]
        assert (k - 1) * ms in stamps and k * ms not in stamps, (k, stamps[-5:])   # the step named is the hole
        assert rig.wait_for(rig.bridge.stopped, 1.0), (rig.bridge.unstopped(), rig.feedback())
        assert rig.loop.failed is None


def test_a_fault_from_another_node_ends_a_lockstep_wait_at_once_and_latches_like_a_drives():
    """Observed: ft_sensor_driver latched `sensor status 0x80000000` and answered no more steps;
    servo_bridge resent the step for 5 s and failed the run with `ft_sensor_driver went silent`.
    BridgeLoop.fault (servo_bridge: /run_fault) ends the wait for that step at once and the bridge
    latches the cause as it does a drive's: FAULT, the drives quick-stopped, no StepUnanswered."""
    ms = 1_000_000
    cause = "ft_sensor_driver: F/T fault latched: sensor status 0x80000000"
    with EmulatedRig("epos4", timing="lockstep", start=False) as rig:
        loop = rig.loop
        _answer_every_step(rig, until_ns=50 * ms)
        loop.start()
        assert rig.wait_for(lambda: loop.published_ns == 50 * ms, 5.0), (loop.k, rig.bridge.status())
        loop.fault(cause)
        assert rig.wait_state("FAULT", 1.0), rig.bridge.status()
        assert rig.bridge.faults == [cause] and rig.bridge.latched() == f"FAULT: {cause}"
        assert ("error", cause) in rig.events
        assert loop.resends.count < loop.resends.limit and loop.failed is None
        assert rig.wait_for(rig.bridge.stopped, 1.0), (rig.bridge.unstopped(), rig.feedback())
        assert all(f.state == "quick_stop" for f in rig.feedback()), rig.feedback()


def test_the_free_run_watchdog_names_the_node_that_stopped_answering():
    """Observed: run_hw.sh --emulate --composed --timing free-run --inject ft_dropout@2 ended with
    `QUICK_STOP: command watchdog`: the dropout left the steps without /wrench, the watchdog
    fired 50 ms later, before the F/T fault latched. The watchdog's cause now names the first
    answer of the chain that stopped after the last command, and its node."""
    import re
    import threading

    with EmulatedRig("epos4") as rig:
        loop, quiet = rig.loop, threading.Event()
        assert rig.wait_running(2.0), rig.bridge.status()

        def chain(ns, q, qd, effort):   # the graph: every step answered until the F/T source goes quiet
            rig.states.append((ns, q, qd, effort))
            if not quiet.is_set():
                for topic in ("/wrench", "/commanded_pose", "/joint_command"):
                    loop.answers.saw(topic, ns)
                loop.set_command(ns, q, None)

        loop.on_state = chain
        assert rig.wait_for(lambda: loop.command_ns > rig.states[0][0], 1.0)
        time.sleep(0.05)
        quiet.set()
        assert rig.wait_state("QUICK_STOP", 2.0), rig.bridge.status()
        last = (loop.command_ns - rig.states[0][0]) / 1e9           # from the run's first stamp
        cause = rig.bridge.faults[0]
        assert re.fullmatch(r"command watchdog: no command for 0\.\d{3} s \(command_timeout_s 0\.05\): "
                            rf"nothing on /wrench after {last:.6f} s: ft_sensor_driver went silent", cause), cause


def test_a_free_run_watchdog_after_a_stall_of_the_cycle_says_the_process_did_not_run():
    """Seen once in 20 of issue 25's target runs (two busy loops, the live view): a quick stop
    "nothing on /wrench after 3.011 s: ft_sensor_driver went silent" in a run with 7 % of its
    cycles skipped. A stall of the process between a step's joint state and its deliveries leaves
    the next hop unanswered when the late tick comes: the cause says that the cycle came late.
    Here the chain's callback (on the loop's thread) blocks 80 ms once, answering nothing."""
    import re

    with EmulatedRig("epos4") as rig:
        loop = rig.loop
        stalled = []
        assert rig.wait_running(2.0), rig.bridge.status()

        def chain(ns, q, qd, effort):   # every step answered, until one that blocks the cycle's thread
            rig.states.append((ns, q, qd, effort))
            if len(rig.states) == 20:
                stalled.append(ns)
                time.sleep(0.08)
                return
            for topic in ("/wrench", "/commanded_pose", "/joint_command"):
                loop.answers.saw(topic, ns)
            loop.set_command(ns, q, None)

        loop.on_state = chain
        assert rig.wait_state("QUICK_STOP", 2.0), rig.bridge.status()
        cause = rig.bridge.faults[0]
        found = re.fullmatch(r"command watchdog: no command for 0\.\d{3} s \(command_timeout_s 0\.05\): "
                             r"nothing on /wrench after \d+\.\d{6} s: ft_sensor_driver went silent; this cycle came "
                             r"(\d\.\d{3}) s after the one before: the process did not run \(the machine's load, or a "
                             r"callback that blocked\)", cause)
        assert found and float(found.group(1)) >= 0.08 and stalled, cause


def test_a_free_run_emulated_plant_follows_the_wall_clock():
    """Real drives run on the wall clock: a SYNC 3 periods after the last finds the plant moved
    through the ramp to the latched target, then held there for the 2 periods it missed, as a
    twin plant stepped by hand; jitter under half a period holds nothing; in lockstep nothing."""
    import numpy as np

    from avic_control.build import build_plant
    from avic_control.scenario import load_scenario
    from avic_hw_bridge.emulated.arm import EmulatedArm

    sc = load_scenario("flat")
    period = sc.period_s
    free, lockstep, twin = EmulatedArm(sc, realtime=True), EmulatedArm(sc), build_plant(sc)
    q0 = free.plant.q.copy()
    target = q0 + np.array([0.002, -0.001, 0.0])
    for arm in (free, lockstep):
        arm.catch_up(100.0)                          # SYNC 1: the origin
        arm.latch(target, [True] * 3)
        arm.advance()
        arm.catch_up(100.0 + 1.4 * period)           # SYNC 2, 0.4 period late: on time
    assert free.steps == lockstep.steps == 1 and free.held_periods == 0
    free.catch_up(100.0 + 3.0 * period)
    lockstep.catch_up(100.0 + 3.0 * period)
    assert (free.steps, free.held_periods) == (3, 2)
    assert (lockstep.steps, lockstep.held_periods) == (1, 0)
    twin.step(q0, (target - q0) / period)
    twin.step(target)
    twin.step(target)
    np.testing.assert_allclose(free.plant.q, twin.q, rtol=0, atol=1e-12)
    assert abs(free.demand(0) - target[0]) < 1e-15


def test_a_free_run_emulated_plant_a_period_ahead_of_a_sync_waits_for_it():
    """SYNCs bunched (the master's first ticks, one late and the next on time): the plant, a period
    ahead of the SYNC's arrival, is not integrated on at it, and is on the arrivals' grid again at
    the next."""
    import numpy as np

    from avic_control.build import build_plant
    from avic_control.scenario import load_scenario
    from avic_hw_bridge.emulated.arm import EmulatedArm

    sc = load_scenario("flat")
    period = sc.period_s
    arm, twin = EmulatedArm(sc, realtime=True), build_plant(sc)
    q0 = arm.plant.q.copy()
    for at in (0.0, 2.0, 2.4, 3.0, 4.0):   # arrivals in periods: a late one, then one 0.4 period after it
        arm.catch_up(100.0 + at * period)
        arm.latch(q0, [True] * 3)
        arm.advance()
    # integrated after 0, 2 (one period held first), 3 and 4; not after 2.4 (the plant was at 3 already)
    assert (arm.steps, arm.held_periods, arm.early_syncs) == (5, 1, 1)
    for _ in range(5):
        twin.step(q0)
    np.testing.assert_allclose(arm.plant.q, twin.q, rtol=0, atol=1e-12)


def test_a_free_run_emulated_plant_samples_a_sync_at_its_time_since_the_first_not_the_nearest_period():
    """Observed at 1 kHz: the master's first SYNC came 0.4 ms off the grid the rest kept. Counted
    in whole periods from it, every SYNC sampled the plant at the nearest period, 0.4 ms from
    its own time since the first (1.0 N off the batch run at a stiffness step). After
    GRID_SYNCS the plant steps on the SYNCs' grid, its clock shifted by as much: a SYNC samples
    it at its own time since the first, the plant's time 0, to within the jitter."""
    import numpy as np

    from avic_control.scenario import load_scenario
    from avic_hw_bridge.emulated.arm import GRID_SYNCS, EmulatedArm

    sc = load_scenario("flat")
    period = sc.period_s
    rng = np.random.default_rng(1)
    arm = EmulatedArm(sc, realtime=True)
    q0 = arm.plant.q.copy()
    late = []
    for k in range(GRID_SYNCS[1] + 30):
        since_first = 0.0 if k == 0 else (k - 0.4 + rng.uniform(0.0, 0.05)) * period
        arm.catch_up(100.0 + since_first)
        late.append(since_first - arm.plant.t)    # the SYNC's time less the plant's it samples
        arm.latch(q0, [True] * 3)
        arm.advance()
    late = np.asarray(late) / period
    assert np.all(np.abs(late[GRID_SYNCS[1] + 1:]) < 0.05)          # rounded to whole periods: -0.4
    assert np.allclose(late[1:GRID_SYNCS[1]], -0.4, atol=0.05)
    assert arm.held_periods + arm.early_syncs <= 1


def test_no_sync_of_a_free_run_emulated_arm_imports_a_module():
    """Seen in a third of the 1 kHz composed free-runs: the last of GRID_SYNCS took 15-23 ms (the
    grid's median by numpy, whose first call imports numpy.ma), 21 SYNCs unanswered, and the
    master latched 'feedback lost (21 cycles)' on every drive 0.15 s into the run. A fresh
    interpreter, as drive_emulator is: the SYNCs up to and past the grid's import nothing."""
    code = """
import sys
from avic_control.scenario import load_scenario
from avic_hw_bridge.emulated.arm import GRID_SYNCS, EmulatedArm
sc = load_scenario("flat")
arm = EmulatedArm(sc, realtime=True)
q0 = arm.plant.q.copy()
def sync(k):
    arm.catch_up(100.0 + (k - 0.4 if k else 0.0) * sc.period_s)
    arm.latch(q0, [True] * 3)
    arm.advance()
sync(0); sync(1)
before = set(sys.modules)
for k in range(2, GRID_SYNCS[1] + 5):
    sync(k)
print(sorted(set(sys.modules) - before), round(arm.plant.time_offset_s / sc.period_s, 3))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["[]", "-0.4"]


@pytest.mark.parametrize("profile", PROFILES)
def test_free_run_cycles_on_the_callers_thread_read_the_bus_there_and_hand_it_back(profile):
    """start(thread=False) + tick() (servo_bridge's free-run): the bus's receive thread stops and
    the cycle reads the frames itself; the SYNC's answer is in when wait_feedback returns, the
    DDS-copy slot (on_sent) comes between the send and that wait; stop() starts the thread again."""
    order = []
    with EmulatedRig(profile, start=False, loop_kw={"on_sent": lambda: order.append("sent")}) as rig:
        bus = rig.hw.bus
        for name in ("send", "wait_feedback"):
            inner = getattr(bus, name)
            setattr(bus, name, lambda *a, _inner=inner, _name=name: (order.append(_name), _inner(*a))[1])
        rig.loop.start(thread=False)
        assert bus.reception.holder.notifier is None               # the cycle reads the bus now
        deadline = time.monotonic() + 3.0
        while rig.bridge.state != "RUNNING" and time.monotonic() < deadline:
            rig.loop.tick()
            time.sleep(rig.loop.period_s)
        assert rig.bridge.state == "RUNNING", (rig.bridge.status(), rig.events)
        before = len(rig.states)
        for _ in range(50):
            rig.loop.tick()
            rig.loop.set_command(rig.loop.published_ns, rig.states[-1][1], None)
            time.sleep(rig.loop.period_s)
        assert order[:3] == ["send", "sent", "wait_feedback"] and order.count("sent") == order.count("send")
        assert rig.bridge.state == "RUNNING" and rig.loop.failed is None
        # the feedback came in through the cycle's own reads (a late one is counted, not lost: a
        # loaded machine delays some; none came without the reads)
        assert len(rig.states) - before >= 25, rig.bridge.status()
        assert len(rig.loop.stats.command) >= 25                       # SYNC -> its command, measured
        rig.loop.stop()
        assert bus.reception.holder.notifier is not None            # a receive thread again
        before = len(rig.states)
        rig.loop.start()                                             # and the loop's own thread works on it
        assert rig.wait_for(lambda: len(rig.states) > before + 20, 2.0)


def test_a_free_run_cycle_is_stamped_at_its_sync_and_reports_its_transitions_after_it():
    """Observed at 1 kHz: a run's first cycle reported its transitions (~0.6 ms) before its SYNC,
    and was stamped at its tick: its SYNC came 0.8 ms after the stamp. The emulated drives count
    their plant's periods from the first SYNC, so the plant ran a period behind the stamps all
    run (2 N off the batch run at each stiffness step). Now the stamp is taken after the bridge's
    step, at the send, and the transitions are reported after the SYNC, before its answer."""
    order = []
    with EmulatedRig("epos4", start=False, loop_kw={"on_sent": lambda: order.append("sent")}) as rig:
        bus, loop = rig.hw.bus, rig.loop
        send, step, on_event = bus.send, loop.bridge.step, loop.on_event
        bus.send = lambda *a: (order.append("send"), send(*a))[1]
        loop.bridge.step = lambda *a: (order.append(("step", time.time_ns())), step(*a))[1]
        loop.on_event = lambda *a: (order.append("event"), on_event(*a))[1]
        loop.start(thread=False)
        order.clear()                                  # start's own report (avic_control.realtime)
        loop.tick()
        stamp = loop.stamp_ns
    first = order[:order.index("sent")]
    assert first[0][0] == "step" and first[1] == "send" and first.count("event") >= 1, order
    assert stamp >= first[0][1]                       # at the send, after the bridge's step


def test_the_emulated_epos4s_answer_a_sync_lowest_cob_id_first():
    """All drives' TPDOs of one SYNC in CAN arbitration order: every TPDO1 (0x181..) before any
    TPDO2 (0x281..), so the bridge's feedback (the TPDO1s) is complete as early as it can be."""
    import can

    with EmulatedRig("epos4", tpdo2_every=1) as rig:
        assert rig.wait_running(2.0), (rig.bridge.status(), len(rig.states))
        rig.follow(lambda t, q0: q0)
        with can.Bus(interface="virtual", channel=rig.channel) as spy:
            # 150 SYNCs, however long a loaded machine takes (94 came in 0.3 s on one)
            frames, deadline = [], time.monotonic() + 10.0
            while frames.count(0x80) < 150 and time.monotonic() < deadline:
                msg = spy.recv(0.05)
                if msg is not None:
                    frames.append(msg.arbitration_id)
        rig.stop_following()
    bursts, current = [], None
    for cob_id in frames:
        if cob_id == 0x80:
            current = []
            bursts.append(current)
        elif current is not None and cob_id & 0x780 in (0x180, 0x280):   # TPDO1, TPDO2
            current.append(cob_id)
    full = [b for b in bursts if len(b) == 6]
    assert len(full) > 100, bursts[:5]
    assert all(b == [0x181, 0x182, 0x183, 0x281, 0x282, 0x283] for b in full), [b for b in full if b != sorted(b)][:3]


def test_the_emulated_epos4s_answer_a_sync_with_what_they_sampled_after_the_last_unless_it_changed():
    """The answer to a SYNC is sampled and encoded at the end of the last SYNC's work (the plant
    already holds the state it samples) and sent as it is; a change in between (here a fault)
    has it sampled again at the SYNC. Lockstep: in free-run the SYNCs of this test, a few ms
    apart, would find the plant held for the periods between them (a change too)."""
    import struct
    from unittest import mock

    import can

    with EmulatedRig("epos4", timing="lockstep", start=False) as rig:   # configured, OPERATIONAL, no cycle
        em = rig.emulator
        with can.Bus(interface="virtual", channel=rig.channel) as spy:
            def tpdo1s():
                ahead = em._answer
                ahead.send = mock.Mock(wraps=ahead.send)
                while spy.recv(0) is not None:      # the virtual bus queues a frame as it is sent
                    pass
                em.on_sync(0x80, b"", time.time())
                out = {}
                while (msg := spy.recv(0)) is not None:
                    if msg.arbitration_id & 0x780 == 0x180:
                        out[msg.arbitration_id] = struct.unpack("<Hi", msg.data)
                return out, ahead.send.call_count

            em.on_sync(0x80, b"", time.time())
            first, sent_ahead = tpdo1s()
            assert sent_ahead == 1
            positions = [d.scaling.rad_to_inc(float(em.sampled[0][d.joint])) for d in em.drives]
            assert [first[0x181 + j][1] for j in range(3)] == positions
            em.inject("emcy", joint=1)
            second, sent_ahead = tpdo1s()
            assert sent_ahead == 0                              # sampled again at the SYNC
            assert second[0x182][0] & 0x004F == 0x0008          # drive 2 in FAULT
            assert second[0x181][0] == first[0x181][0] == 0x0240   # SWITCH ON DISABLED, as before


def test_a_tpdo_of_sampled_objects_is_packed_at_once_into_the_bytes_its_objects_read_give():
    """The cyclic TPDOs (statusword + position, velocity + torque) are encoded from a sample by
    one struct (Pdo.pack): the same bytes as the mapped objects read one by one, over signs,
    a torque out of range and a faulted drive's statusword."""
    import numpy as np

    with EmulatedRig("epos4", timing="lockstep", start=False) as rig:   # configured, OPERATIONAL, no cycle
        em = rig.emulator
        samples = [tuple(np.array(v, dtype=float) for v in sample) for sample in (
            ([0.1, -1.2, 2.5], [0.0, 3.0, -7.5], [0.5, -2.0, 60.0]),
            ([-3.0, 0.0, 1e-6], [-0.01, 0.02, 40.0], [-1e5, 1e5, -0.3]))]
        for fault in (False, True):
            if fault:
                em.inject("emcy", joint=2)
            for d in em.drives:
                assert [pdo.pack is not None for pdo in d.pdos.tpdos] == [True, True]
                for sampled in samples:
                    for pdo in d.pdos.tpdos:
                        one_by_one = b"".join(d.read(i, s, sampled) for i, s, _ in pdo.mapped)
                        assert pdo.pack(sampled) == one_by_one, (d.joint, hex(pdo.cob_id), sampled)
        assert em.drives[2].dev.state == "FAULT"


def test_on_the_cycle_the_master_heartbeat_goes_with_the_cycles_frames():
    """Free-run cycles on the caller's thread (servo_bridge's ticks): the master's heartbeat goes
    out after the SYNC of a cycle every heartbeat_ms, from no thread of its own; stop() gives it
    its periodic task back."""
    import threading

    import can

    with EmulatedRig("epos4", start=False) as rig:
        bus = rig.hw.bus
        with can.Bus(interface="virtual", channel=rig.channel) as spy:
            rig.loop.start(thread=False)
            assert bus._hb_task is None

            def own_thread():
                return [t for t in threading.enumerate() if t.name == "Cyclic send task for 0x77F"]
            deadline = time.monotonic() + 1.0
            while own_thread() and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not own_thread()
            start = time.monotonic()
            while time.monotonic() - start < 0.5:
                rig.loop.tick()
                time.sleep(rig.loop.period_s)
            frames = []
            while (msg := spy.recv(0)) is not None:
                frames.append(msg.arbitration_id)
            rig.loop.stop()
            beats = [i for i, cob_id in enumerate(frames) if cob_id == 0x77F and i > frames.index(0x80)]
            assert 10 <= len(beats) <= 0.5 / (bus.heartbeat_ms / 1000) + 1, frames[:40]
            # with a cycle's frames: the master's last frame before each is that cycle's SYNC
            master = (0x80, 0x201, 0x202, 0x203)
            assert all([f for f in frames[:i] if f in master][-1] == 0x80 for i in beats), frames[:40]
            assert bus._hb_task is not None                             # its thread again
            deadline = time.monotonic() + 10.0    # generous: a loaded host delays the periodic thread
            got = 0
            while got < 5 and time.monotonic() < deadline:
                msg = spy.recv(0.05)
                got += msg is not None and msg.arbitration_id == 0x77F
            assert got >= 5                       # heartbeats with no cycle running: from its thread


def test_a_free_run_sync_taken_a_period_after_it_came_is_counted_late():
    """An emulator that fell behind (its CPU taken) counts the SYNCs it takes a period or more
    after they came (drive_emulator prints them); it still answers them. Lockstep counts none."""
    import can

    from avic_control.scenario import load_scenario
    from avic_hw_bridge.emulated.arm import EmulatedArm

    sc = load_scenario("flat")
    free, lockstep = EmulatedArm(sc, realtime=True), EmulatedArm(sc)
    free.count_late(time.time() + 0.5)               # came "0.5 s ahead": in time however late this runs
    assert free.late_syncs == 0
    free.count_late(time.time() - 2 * sc.period_s)
    lockstep.count_late(time.time() - 1.0)
    assert (free.late_syncs, lockstep.late_syncs) == (1, 0)

    with EmulatedRig("epos4", start=False) as rig:   # configured, OPERATIONAL, no cycle running
        em = rig.emulator
        with can.Bus(interface="virtual", channel=rig.channel) as spy:
            def tpdos_after(arrived):
                em.on_sync(0x80, b"", arrived)
                out, deadline = [], time.monotonic() + 0.2    # heartbeats keep coming: a window
                while (left := deadline - time.monotonic()) > 0:
                    msg = spy.recv(left)
                    if msg is not None and msg.arbitration_id & 0x780 == 0x180:
                        out.append(msg.arbitration_id)
                return out
            assert tpdos_after(time.time() + 0.5) == [0x181, 0x182, 0x183] and em.arm.late_syncs == 0
            assert tpdos_after(time.time() - 2 * sc.period_s) == [0x181, 0x182, 0x183]
            assert em.arm.late_syncs == 1
