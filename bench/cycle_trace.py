"""Run an avic executable with the time line of its free-run cycles recorded (a bench helper,
not a node).

    python bench/cycle_trace.py MODULE [args...]       e.g. avic_bringup.control_chain --node ...

Before MODULE's main() runs, these are wrapped to note their start and end (time.monotonic, s):
  tick      avic_hw_bridge.bridge.BridgeLoop.tick: one free-run cycle (servo_bridge's), from the
            drives' SYNC to the joint state published;
  feedback  the drive bus's wait_feedback in it: the wait for the drives' answer;
  flush     avic_ros.intra_process.IntraProcessBus.flush: the observers' slot (DDS copies and the
            recording), in the tick while it waits for the drives;
  pump      IntraProcessBus._pump: the chain's deliveries (its nodes' work) between two ticks;
and each garbage collection (gc.callbacks: its start and generation). Cost: two clock reads and
an append per span, a few a cycle. Between the first and the second SIGUSR2 only.

Environment:
  AVIC_CYCLE_OUT  write {"spans": {kind: [[start, end], ...]}, "gc": [[start, generation], ...]}
                  as JSON there at the second SIGUSR2.
"""
from __future__ import annotations

import gc
import importlib
import json
import os
import signal
import sys
import time
from pathlib import Path

SPANS: dict[str, list] = {"tick": [], "feedback": [], "flush": [], "pump": []}
COLLECTIONS: list = []
_on = [False]


def _spanned(cls, name: str, kind: str) -> None:
    inner = getattr(cls, name)
    spans, clock = SPANS[kind], time.monotonic

    def wrapper(*args, **kwargs):
        if not _on[0]:
            return inner(*args, **kwargs)
        t0 = clock()
        try:
            return inner(*args, **kwargs)
        finally:
            spans.append((t0, clock()))

    wrapper.__wrapped__ = inner
    setattr(cls, name, wrapper)


def _on_gc(phase: str, info: dict) -> None:
    if _on[0] and phase == "start":
        COLLECTIONS.append((time.monotonic(), info.get("generation", -1)))


def instrument() -> None:
    from avic_hw_bridge.bridge import BridgeLoop
    from avic_hw_bridge.drives.epos4 import Epos4Bus
    from avic_hw_bridge.drives.myrio import MyRioBus
    from avic_ros.intra_process import IntraProcessBus

    _spanned(BridgeLoop, "tick", "tick")
    _spanned(Epos4Bus, "wait_feedback", "feedback")
    _spanned(MyRioBus, "wait_feedback", "feedback")
    _spanned(IntraProcessBus, "flush", "flush")
    _spanned(IntraProcessBus, "_pump", "pump")
    gc.callbacks.append(_on_gc)


def main() -> int:
    module_name, sys.argv = sys.argv[1], [sys.argv[1]] + sys.argv[2:]
    module = importlib.import_module(module_name)
    instrument()
    out = os.environ.get("AVIC_CYCLE_OUT")
    marks = [0]

    def mark(*_):
        marks[0] += 1
        _on[0] = marks[0] == 1
        if marks[0] == 2 and out:
            Path(out).write_text(json.dumps({"spans": SPANS, "gc": COLLECTIONS}))

    signal.signal(signal.SIGUSR2, mark)
    return module.main()


if __name__ == "__main__":
    sys.exit(main())
