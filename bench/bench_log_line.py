"""What one log line of an rclpy logger costs the logging thread: rclpy's caller lookup against
rclpy_workarounds.quick_log_callers, side by side in one run.

    .venv/bin/python bench/bench_log_line.py [--lines 300] [--rounds 3]

Each arm runs a probe file (a caller with a source, as a node is) in a process of its own with
control_chain's modules imported (the process a composed chain logs from: ~800 modules, which
rclpy's lookup walks), in the loopback avic DDS environment; it logs `--lines` info lines on a
node's child logger (as AvicNode.tell does; the output to a pipe, read and dropped) and times
each call's thread CPU (time.thread_time_ns).
The arms alternate round by round. Prints p50 and mean per arm and round and exits 0.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PROBE = """
import json, sys, time
import rclpy
from rclpy.node import Node
import avic_bringup.control_chain  # noqa: F401 - the modules of a composed chain's process
if sys.argv[1] == "quick":
    from avic_ros.rclpy_workarounds import quick_log_callers
    quick_log_callers()
rclpy.init(args=["bench_log_line"])
node = Node("bench_log_line")
log = node.get_logger().get_child("progress")
for _ in range(20):
    log.info("warm-up")
cpu = []
for i in range(int(sys.argv[2])):
    t0 = time.thread_time_ns()
    log.info(f"servo_bridge: {i} cycles at 1000 Hz, 0 skipped")
    cpu.append((time.thread_time_ns() - t0) / 1e3)
node.destroy_node()
rclpy.try_shutdown()
print(json.dumps({"cpu_us": cpu, "modules": len(sys.modules)}))
"""


def run_arm(probe: Path, arm: str, lines: int, env: dict) -> dict:
    done = subprocess.run([sys.executable, str(probe), arm, str(lines)], capture_output=True, text=True,
                          env=env, timeout=120)
    if done.returncode != 0:
        raise RuntimeError(f"{arm}: exit {done.returncode}: {done.stderr[-500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    if args.lines < 1 or args.rounds < 1:
        ap.error("--lines and --rounds >= 1")
    from avic_ros import env as ros_env

    env = dict(ros_env.ros_environment(None), PYTHONPATH=str(ROOT))
    print(f"one info line's thread CPU (us), {args.lines} lines an arm a round, control_chain's modules imported")
    print("  round  arm     modules    p50    mean")
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "log_line_probe.py"   # a caller with a source file, as a node's
        probe.write_text(PROBE)
        for r in range(args.rounds):
            for arm in ("rclpy", "quick"):
                res = run_arm(probe, arm, args.lines, env)
                cpu = sorted(res["cpu_us"])
                print(f"  {r + 1:5d}  {arm:6s} {res['modules']:8d} {cpu[len(cpu) // 2]:6.1f} "
                      f"{sum(cpu) / len(cpu):7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
