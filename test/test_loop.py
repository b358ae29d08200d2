"""ClosedLoop.fill (run_steps, compiled) against ClosedLoop.step (the pieces one by one, as the
nodes run them): the same numbers bit for bit, and the same state left in every piece."""
import numpy as np
import pytest

from avic_control.loop import ClosedLoop
from avic_control.scenario import load_scenario
from avic_control.tool_load import NO_TOOL
from avic_sim.simulator import MODE_DTYPE

STEPS = 4000          # past a stiffness switch (flat: 3.5 s) and a few noise blocks (1024 steps each)


def columns(loop: ClosedLoop, steps: int) -> dict:
    first = loop.step()
    cols = {name: np.empty((steps, *np.shape(v)), dtype=MODE_DTYPE if name == "mode" else float)
            for name, v in vars(first).items()}
    for name, v in vars(first).items():
        cols[name][0] = v
    return cols


def stepped_and_filled(scenario: str, controller: str, ik: str, force_limit_N: float | None = None,
                       tool: bool = True):
    sc = load_scenario(scenario)
    loops = ClosedLoop(sc, controller, ik), ClosedLoop(sc, controller, ik)
    for loop in loops:
        if force_limit_N is not None:
            loop.force_loop.force_limit_N = force_limit_N
        if not tool:
            loop.sensor.tool = loop.processor.tool = None
    stepped, filled = (columns(loop, STEPS) for loop in loops)
    for k in range(1, STEPS):
        for name, v in vars(loops[0].step()).items():
            stepped[name][k] = v
    loops[1].fill(filled, 1, 1234)
    loops[1].fill(filled, 1234, STEPS)        # in two calls, as the simulator's progress bar does
    return loops, stepped, filled


def assert_same(loops, stepped, filled):
    for name in stepped:
        assert np.array_equal(stepped[name], filled[name]), name
    a, b = loops
    for piece in ("plant", "processor", "controller", "ik"):
        assert np.array_equal(getattr(a, piece).state, getattr(b, piece).state), piece
    assert a.plant.step_index == b.plant.step_index == STEPS
    assert (a.sensor._next, a.processor.status, a.processor._last_t) == (b.sensor._next, b.processor.status,
                                                                          b.processor._last_t)
    assert np.array_equal(a.processor._output, b.processor._output)
    fa, fb = a.force_loop, b.force_loop
    assert (fa.t, fa.mode, fa._paused) == (fb.t, fb.mode, fb._paused)
    assert np.array_equal(fa.x_c, fb.x_c) and np.array_equal(a.controller.force_error, b.controller.force_error)
    assert getattr(a.controller, "in_contact", None) == getattr(b.controller, "in_contact", None)
    a.step(), b.step()                          # and the next step goes on from the same state
    assert np.array_equal(a.ik.q, b.ik.q)


@pytest.mark.parametrize("scenario, controller, ik", [
    ("flat", "avic", "dls"), ("flat", "classical", "dls-sa"), ("crack", "avic", "dls-sa"),
    ("burr", "classical", "dls"), ("slope", "avic", "dls")])
def test_fill_equals_step_bit_for_bit(scenario, controller, ik):
    assert_same(*stepped_and_filled(scenario, controller, ik))


@pytest.mark.parametrize("controller", ["avic", "classical"])
def test_fill_hands_the_steps_it_cannot_take_to_step(controller):
    """A force limit under the contact force: retract, hold the command, rebase when it drops;
    those steps go through step(), the others through run_steps, and nothing differs."""
    loops, stepped, filled = stepped_and_filled("flat", controller, "dls", force_limit_N=21.0)
    modes = set(stepped["mode"].tolist())
    assert "retract" in modes and "contact" in modes
    assert_same(loops, stepped, filled)


def test_fill_equals_step_without_a_tool():
    """No tool on the sensor nor in the chain: run_steps gets NO_TOOL for both (a tuple of a
    tool's type), and the samples carry no weight."""
    loops, stepped, filled = stepped_and_filled("flat", "avic", "dls", tool=False)
    assert loops[0].sensor.compiled_args()[4:] == loops[0].processor.compiled_args()[5:7] == (NO_TOOL, False)
    assert_same(loops, stepped, filled)
