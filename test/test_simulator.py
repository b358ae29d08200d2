"""avic_sim.simulator: a run's duration (Scenario.run_duration) and its memory per step."""
import math
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from avic_control.loop import ClosedLoop
from avic_control.scenario import load_scenario
from avic_sim.simulator import run, run_metrics


@pytest.mark.parametrize("duration, message", [
    (math.inf, "finite"), (math.nan, "finite"), (-1.0, "finite number of seconds > 0"),
    (1e9, "past flat's longest meaningful run, 14.375 s"), (30.0, "arm's reach, 0.574 m"),
])
def test_a_duration_that_is_not_finite_or_past_the_path_is_refused(duration, message):
    with pytest.raises(ValueError, match=message):
        run(load_scenario("flat"), duration=duration, progress=False)


def test_a_run_to_the_longest_duration_keeps_contact():
    # Run for 30 s, flat lost contact 50 % of the time (the arm stretched out past its reach);
    # up to max_duration_s it holds the force.
    sc = load_scenario("flat")
    log = run(sc, duration=sc.max_duration_s, progress=False)
    m = run_metrics(log)
    assert log.t[-1] == pytest.approx(14.375, abs=1e-3)
    assert m["contact_lost_fraction"] == 0.0 and m["force"]["rms_error_N"] < 0.35
    assert m["manipulability"]["min"] > 30e-4  # 34.6 cm^2 at the end; 0.29 cm^2 at 30 s


def test_zero_is_the_scenario_duration():
    sc = load_scenario("flat", {"duration_s": 0.3})
    assert run(sc, duration=0, progress=False).t[-1] == pytest.approx(0.3)


def test_memory_per_step_is_the_logs_columns():
    """Peak traced memory per step of a run, against the bytes a step its RunLog holds (324 for
    the 3R arm). A list of per-step Sample objects took ~1900 bytes a step (2.3 MB per
    simulated second), 40 MB a wall second at `--duration 1e9`."""
    sc = load_scenario("flat")
    run(sc, duration=0.01, progress=False)  # load the compiled kernels before tracing

    def peak(duration):
        loop = ClosedLoop(sc)
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            log = run(sc, duration=duration, progress=False, loop=loop)
            return tracemalloc.get_traced_memory()[1] - base, log
        finally:
            tracemalloc.stop()

    short, _ = peak(0.5)
    long, log = peak(1.5)
    per_step = (long - short) / 1000
    log_per_step = sum(v.nbytes for v in vars(log).values() if isinstance(v, np.ndarray)) / log.t.size
    assert log_per_step == 324
    assert per_step < 1.25 * log_per_step, per_step


@pytest.mark.parametrize("duration, steps", [(0.0015, 2), (0.002, 3), (0.0029999, 3), (0.003, 4)])
def test_a_duration_between_two_steps_ends_on_the_step_before_it(duration, steps):
    """One step count (Scenario.steps): the steps stamped k * period at or before the duration.
    The batch had round(d / period) + 1 (3 steps for 1.5 ms at 1 ms) and the nodes floor (2)."""
    sc = load_scenario("flat")
    assert sc.steps(duration) == steps
    log = run(sc, duration=duration, progress=False)
    assert len(log.t) == steps and log.t[-1] == pytest.approx((steps - 1) * sc.period_s)


def test_a_node_stops_on_the_batch_runs_last_step(ros_processes):
    """AvicNode counts the steps as the batch does, and ends on the last one's stamp (stop_ns):
    with stop_ns at the duration, 1.5 ms, a node waited for a stamp past the last step's (1 ms)."""
    code = textwrap.dedent("""
        import rclpy
        from avic_ros.nodes.impedance_controller import ImpedanceController

        rclpy.init(args=["--ros-args", "-p", "stop_after_s:=0.0015"])
        node = ImpedanceController()
        print(node.steps, node.stop_ns)
        node.destroy_node()
    """)
    proc = ros_processes.start("impedance_controller", [sys.executable, "-c", code])
    assert proc.wait(60) == 0, proc.stderr()[-3000:]
    assert proc.stdout().split() == ["2", "1000000"]
