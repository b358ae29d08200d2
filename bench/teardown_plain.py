"""Run a node module with run()'s DDS tear-down not pinned to one CPU (teardown.pinned_to_one_cpu a
no-op, for bench_teardown.py's comparison):

    python bench/teardown_plain.py avic_sim.nodes.plant_sim --ros-args ...
"""
import contextlib
import runpy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avic_ros import teardown  # noqa: E402

teardown.pinned_to_one_cpu = contextlib.nullcontext
module = sys.argv.pop(1)
runpy.run_module(module, run_name="__main__", alter_sys=True)
