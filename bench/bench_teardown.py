"""Node exits whose DDS tear-down hangs: the free-run graph started over and over, with run()'s
tear-down as it is and without teardown.pinned_to_one_cpu, side by side in one run.

    .venv/bin/python bench/bench_teardown.py [--runs 40] [--groups 2] [--keep DIR]

Each run starts recorder, ft_sensor_driver, impedance_controller, ik_resolver and plant_sim
(flat, 0.5 s, free-run) as separate processes, `--groups` graphs at once on domains of their
own (the load under which the hang shows), and waits for all five to end. An exit "hung" when
its DDS tear-down outlived teardown.DDS_TEARDOWN_S (its stderr says so; the exit code is still
the run's). The "plain" arm runs every node through bench/teardown_plain.py, which replaces
pinned_to_one_cpu with a no-op; the arms alternate run by run, so both see the same machine.
Prints the counts and exits 0 whatever they are (bench/RESULTS.md has the history).
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

from avic_ros.env import free_domain_id  # noqa: E402
from ros_processes import NODE_MODULES, RosProcessGroup  # noqa: E402

PLAIN = ROOT / "bench" / "teardown_plain.py"
ARMS = ("pinned", "plain")


def run_graph(out: Path, plain: bool) -> list[tuple[str, int, bool]]:
    """One free-run graph; (node, exit code, hung in its clean-up) per process."""
    group = RosProcessGroup(free_domain_id(), out)
    common = ["scenario:=flat", "stop_after_s:=0.5"]
    procs = []
    for name, module in NODE_MODULES.items():
        args = ["--ros-args", "--params-file", str(ROOT / "config" / f"{name}.yaml")]
        extra = common + ([f"output:={out / 'run.mcap'}"] if name == "recorder" else []) \
            + (["lockstep:=false"] if name == "plant_sim" else [])
        for p in extra:
            args += ["-p", p]
        argv = [sys.executable, str(PLAIN), module, *args] if plain else [sys.executable, "-m", module, *args]
        procs.append(group.start(name, argv))
    deadline = time.monotonic() + 120
    while any(p.running() for p in procs) and time.monotonic() < deadline:
        time.sleep(0.1)
    codes = group.stop_all()
    return [(p.name, codes[p.name], "DDS tear-down outlived" in p.stderr()) for p in procs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40, help="graph runs per arm (default 40)")
    ap.add_argument("--groups", type=int, default=2, help="graphs at once (default 2)")
    ap.add_argument("--keep", type=Path, help="keep every run's logs under this directory")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.groups < 1:
        ap.error("--runs and --groups must be >= 1")
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_teardown_"))
    tally = {arm: {"exits": 0, "hung": 0, "failed": 0, "hung_nodes": []} for arm in ARMS}
    lock = threading.Lock()

    def one(arm: str, k: int, g: int) -> None:
        out = root / f"{arm}_{k:03d}_{g}"
        results = run_graph(out, plain=arm == "plain")
        with lock:
            t = tally[arm]
            t["exits"] += len(results)
            t["hung"] += sum(h for _, _, h in results)
            t["failed"] += sum(code != 0 and not h for _, code, h in results)
            t["hung_nodes"] += [name for name, _, h in results if h]
        if not args.keep and not any(h for _, _, h in results):
            shutil.rmtree(out, ignore_errors=True)

    t0 = time.monotonic()
    for k in range(args.runs):
        for arm in ARMS:
            workers = [threading.Thread(target=one, args=(arm, k, g)) for g in range(args.groups)]
            for w in workers:
                w.start()
            for w in workers:
                w.join()
        if (k + 1) % 5 == 0 or k + 1 == args.runs:
            done = ", ".join(f"{arm} {tally[arm]['hung']}/{tally[arm]['exits']}" for arm in ARMS)
            print(f"[{k + 1}/{args.runs} runs, {time.monotonic() - t0:.0f} s] hung/exits: {done}", flush=True)
    print(f"\n{'tear-down':<10} {'exits':>6} {'hung':>5} {'other failures':>15}  hung nodes")
    for arm in ARMS:
        t = tally[arm]
        print(f"{arm:<10} {t['exits']:>6} {t['hung']:>5} {t['failed']:>15}  {', '.join(t['hung_nodes']) or '-'}")
    print(f"logs of hung runs: {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
