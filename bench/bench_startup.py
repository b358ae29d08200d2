"""Start-up: the wall time of short commands end to end, this checkout beside another, paired.

    .venv/bin/python bench/bench_startup.py [--baseline DIR] [--repeat N] [--only NAME,...] [--fresh]

The commands (issue 26's targets, warm):
  sim-short  avic sim flat --duration 0.01                  <= 0.5 s
  sim        avic sim flat (10 s simulated)                 <= 0.8 s
  graph      scripts/run_sim.sh flat --duration 1           <= 8 s (five processes)
  composed   scripts/run_sim.sh flat --duration 1 --composed <= 5 s
Each tree runs its own: its .venv, its scripts, from its own directory (the scripts' helpers
run `python -`, which imports from the working directory first). DIR (e.g. a `git worktree`
of the previous commit, bootstrapped) is timed beside this checkout: every command once
untimed per tree first (its caches warm: the kernels, .pyc files), then N rounds, each round
both trees back to back, the order swapped every round (ABBA), so that a change of the shared
machine's load hits both alike. PYTHONDONTWRITEBYTECODE is dropped from the commands'
environment, so that the untimed run writes the .pyc files a user's Python keeps (with it set
and none written, every process compiles avic's sources: ~0.2 s each), and ROS_DOMAIN_ID (the
scripts take a free one).
Printed per command: the median and the fastest of each tree, the ratio of the medians
(this / baseline) and the target; the load average before and after.
--fresh: also the first run's compilation once per tree, into an empty directory: this tree's
`python -m avic_control.aot --force --out TMP`; the baseline's `avic sim flat --duration 0.01`
with NUMBA_CACHE_DIR=TMP (the previous commits compiled numba's JIT cache at the first run).
Exit 0 whatever the numbers.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = {
    "sim-short": (["{venv}/bin/avic", "sim", "flat", "--duration", "0.01"], 0.5),
    "sim": (["{venv}/bin/avic", "sim", "flat"], 0.8),
    "graph": (["scripts/run_sim.sh", "flat", "--duration", "1", "--out", "{out}"], 8.0),
    "composed": (["scripts/run_sim.sh", "flat", "--duration", "1", "--composed", "--out", "{out}"], 5.0),
}


def environment() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "ROS_DOMAIN_ID")}
    return env


def timed(tree: Path, argv: list[str], env: dict) -> tuple[float, int]:
    """(wall s, exit code) of argv run in tree (its venv, an output directory of its own)."""
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as out:
        cmd = [a.format(venv=tree / ".venv", out=out) for a in argv]
        start = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - start
    if proc.returncode:
        tail = proc.stderr.strip().splitlines()[-1:] or [""]
        print(f"  {tree.name}: {' '.join(argv[:4])}: exit {proc.returncode}: {tail[0][:160]}", file=sys.stderr)
    return wall, proc.returncode


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def fresh(trees: list[Path], env: dict) -> None:
    for tree in trees:
        with tempfile.TemporaryDirectory(prefix="bench-startup-fresh-") as tmp:
            if (tree / "avic_control" / "aot.py").exists():
                what = "python -m avic_control.aot --force --out TMP"
                cmd, extra = [str(tree / ".venv/bin/python"), "-m", "avic_control.aot", "--force", "--quiet",
                              "--out", tmp], {}
            else:
                what = "NUMBA_CACHE_DIR=TMP avic sim flat --duration 0.01"
                cmd, extra = [str(tree / ".venv/bin/avic"), "sim", "flat", "--duration", "0.01"], {"NUMBA_CACHE_DIR": tmp}
            start = time.perf_counter()
            rc = subprocess.run(cmd, cwd=tree, env={**env, **extra}, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL).returncode
            print(f"fresh {tree}: {what}: {time.perf_counter() - start:.1f} s (exit {rc}) | load {load()}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="another checkout with its own .venv, timed beside this one")
    parser.add_argument("--repeat", type=int, default=5, help="rounds per command (default 5)")
    parser.add_argument("--only", default=",".join(COMMANDS), help=f"commands, comma-separated ({', '.join(COMMANDS)})")
    parser.add_argument("--fresh", action="store_true", help="also time the first run's compilation (once per tree)")
    args = parser.parse_args()
    names = [n for n in args.only.split(",") if n]
    unknown = [n for n in names if n not in COMMANDS]
    if unknown or args.repeat < 1:
        print(f"bench_startup: unknown command {unknown}" if unknown else "bench_startup: --repeat >= 1", file=sys.stderr)
        return 2
    trees = [ROOT] + ([args.baseline.resolve()] if args.baseline else [])
    env = environment()
    print(f"trees: {', '.join(str(t) for t in trees)} | {args.repeat} rounds | load before {load()}")
    if args.fresh:
        fresh(trees, env)
    for name in names:
        argv, target = COMMANDS[name]
        for tree in trees:
            timed(tree, argv, env)   # warm: kernels, numba's cache, .pyc
        walls: dict[Path, list[float]] = {t: [] for t in trees}
        for k in range(args.repeat):
            for tree in (trees if k % 2 == 0 else trees[::-1]):
                wall, rc = timed(tree, argv, env)
                if rc == 0:
                    walls[tree].append(wall)
        cells = []
        for tree in trees:
            w = walls[tree]
            cells.append(f"{tree.name}: median {statistics.median(w):.2f} s, min {min(w):.2f} s ({len(w)} ok)"
                         if w else f"{tree.name}: all failed")
        ratio = ""
        if args.baseline and walls[trees[0]] and walls[trees[1]]:
            ratio = f" | ratio {statistics.median(walls[trees[0]]) / statistics.median(walls[trees[1]]):.2f}"
        print(f"{name:9s} | " + " | ".join(cells) + ratio + f" | target <= {target:g} s | load {load()}")
    print(f"load after {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
