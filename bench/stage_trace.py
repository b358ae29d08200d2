"""Run an avic executable with its CPU time split by stage (a bench helper, not a node).

    python bench/stage_trace.py MODULE [args...]       e.g. avic_bringup.control_chain --node ...

Before MODULE's main() runs, every function and method defined in the modules of STAGES (and the
__init__ of every ROS message class the process uses) is wrapped so that the thread CPU time
(time.thread_time_ns) spent in it, less what the wrapped functions it calls spend, is added to
the cell (node, stage): stage is the wrapped function's STAGES entry; node is the node module
(a module under a `nodes/` package) the call is made for, inherited from the caller, else the
thread's name. Time in C code and in unwrapped code is the caller's. The node code is not
changed. Cost: two thread_time_ns calls and a few list operations per wrapped call, measured at
start (overhead_ns) and written with the cells, so that a reader can take it off each cell.

Environment:
  AVIC_STAGE_OUT  write the cells as JSON there: at SIGUSR2 (as {"marks": [...]}, one snapshot
                  per signal, with time.monotonic_ns) and when main() returns (the last mark).
"""
from __future__ import annotations

import functools
import importlib
import inspect
import json
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = {   # qualified name (or a prefix ending in ".") -> stage; the first match wins
    "avic_ros.messages.cdr": "DDS out",
    "avic_ros.intra_process.IntraProcessBus.flush": "DDS out",
    "rclpy.publisher.Publisher.publish": "DDS out",
    "avic_ros.messages": "messages",
    "avic_ros.intra_process": "bus",
    "avic_ros.delivery": "bus",
    "avic_ros.nodes.": "node",
    "avic_ros.": "ros kit",
    "avic_sim.recording.": "recording",
    "avic_sim.nodes.": "node",
    "avic_hw_bridge.nodes.": "node",
    "avic_control.": "model",
    "avic_sim.": "model",
    "avic_hw_bridge.drives.": "CAN",
    "avic_hw_bridge.udp_can": "CAN",
    "can.": "CAN",
    "avic_hw_bridge.ft_sources.": "F/T source",
    "avic_hw_bridge.": "bridge",
}
MESSAGE_PACKAGES = ("sensor_msgs", "geometry_msgs", "std_msgs", "diagnostic_msgs", "visualization_msgs",
                    "builtin_interfaces", "rosgraph_msgs")

_cpu = time.thread_time_ns
_tls = threading.local()
CELLS: dict = defaultdict(int)        # (node, stage) -> ns
CALLS: dict = defaultdict(int)        # (node, stage) -> wrapped calls


def stage_of(qualname: str) -> str | None:
    for key, stage in STAGES.items():
        if qualname == key or (key.endswith(".") and qualname.startswith(key)) or qualname.startswith(key + "."):
            return stage
    return None


def _wrap(func, stage: str, node: str | None):
    @functools.wraps(func)
    def timed(*args, **kwargs):
        stack = _tls.__dict__.get("stack")
        if stack is None:
            stack = _tls.stack = []
        now = _cpu()
        if stack:
            top = stack[-1]
            CELLS[(top[0], top[1])] += now - top[2]
            owner = node or top[0]
        else:
            owner = node or threading.current_thread().name
        stack.append([owner, stage, now])
        CALLS[(owner, stage)] += 1
        try:
            return func(*args, **kwargs)
        finally:
            end = _cpu()
            top = stack.pop()
            CELLS[(top[0], top[1])] += end - top[2]
            if stack:
                stack[-1][2] = end
    timed.__stage_wrapped__ = True
    return timed


def _node_of(module_name: str) -> str | None:
    parts = module_name.split(".")
    return parts[-1] if len(parts) >= 2 and parts[-2] == "nodes" else None


def instrument() -> int:
    """Wrap what STAGES names in every loaded module, and every reference to it; the count."""
    replaced: dict = {}
    for name, module in list(sys.modules.items()):
        if module is None:
            continue
        if name.split(".")[0] in MESSAGE_PACKAGES and ".msg." in name + ".":
            for cls in vars(module).values():
                if inspect.isclass(cls) and cls.__module__ == name and "__init__" in vars(cls):
                    cls.__init__ = _wrap(cls.__init__, "messages", None)
            continue
        if stage_of(name) is None and not any(key.startswith(name + ".") for key in STAGES):
            continue
        node = _node_of(name)
        for attr, value in list(vars(module).items()):
            if inspect.isfunction(value) and value.__module__ == name and not hasattr(value, "__stage_wrapped__"):
                stage = stage_of(f"{name}.{attr}")
                if stage:
                    replaced[value] = _wrap(value, stage, node)
            elif inspect.isclass(value) and value.__module__ == name:
                for meth, fn in list(vars(value).items()):
                    stage = stage_of(f"{name}.{value.__qualname__}.{meth}")
                    if (stage and inspect.isfunction(fn) and not meth.startswith("__")
                            and not hasattr(fn, "__stage_wrapped__")):
                        setattr(value, meth, _wrap(fn, stage, node))
    for module in list(sys.modules.values()):   # `from x import f` copies: point them at the wrapper
        try:
            items = list(vars(module).items())
        except TypeError:
            continue
        for attr, value in items:
            try:
                wrapper = replaced.get(value)
            except TypeError:
                continue
            if wrapper is not None:
                setattr(module, attr, wrapper)
    return len(replaced)


def overhead_ns(calls: int = 20_000) -> float:
    """The thread CPU a wrapped call costs more than the plain call (the tracer's own cost), ns."""
    def noop():
        return None
    timed = _wrap(noop, "calibration", "calibration")
    best = float("inf")
    for _ in range(5):
        t0 = _cpu()
        for _ in range(calls):
            noop()
        t1 = _cpu()
        for _ in range(calls):
            timed()
        best = min(best, ((_cpu() - t1) - (t1 - t0)) / calls)
    CELLS.pop(("calibration", "calibration"), None)
    CALLS.pop(("calibration", "calibration"), None)
    return best


def _snapshot(overhead: float) -> dict:
    return {"t_ns": time.monotonic_ns(), "overhead_ns": overhead,
            "cells": [[n, s, v, CALLS[(n, s)]] for (n, s), v in list(CELLS.items())]}


def main() -> int:
    module_name, sys.argv = sys.argv[1], [sys.argv[1]] + sys.argv[2:]
    module = importlib.import_module(module_name)
    import rclpy.publisher  # noqa: F401 - its Publisher.publish is a stage
    instrument()
    overhead = overhead_ns()
    out = os.environ.get("AVIC_STAGE_OUT")
    marks: list = []

    def dump(*_):
        marks.append(_snapshot(overhead))
        if out:
            Path(out).write_text(json.dumps({"marks": marks}))

    signal.signal(signal.SIGUSR2, dump)
    try:
        return module.main()
    finally:
        dump()


if __name__ == "__main__":
    sys.exit(main())
