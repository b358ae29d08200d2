"""Free-run deadline misses by mode and rate, beside this machine's own floor, in one run.

    .venv/bin/python bench/bench_rates.py [--duration 10] [--rates 1000,500,250]
        [--modes five,composed,hw] [--scenario flat] [--keep DIR]
        [--recorder inside,process] [--rounds 1] [--load 0] [--live]

For each rate, each mode runs the simulated graph in free-run on the wall clock with the
recorder (plant_sim `lockstep:=false`, steps on the wall clock's period grid; a miss is a
period whose step's command had not arrived by the next tick, or a period of the grid with no
step at all, plant_sim's deadline_misses and periods_skipped, as a share of the periods):
- five:     plant_sim, ft_sensor_driver, impedance_controller, ik_resolver, recorder, one
            process each (scripts/run_sim.sh);
- composed: the five in one control_chain process (in-process delivery; the recorder fed by
            the chain's bus, encoding after each command: run_sim.sh --composed).
Then the floor, at the same rate: a trivial Python loop in its own process on absolute
deadlines, sleeping to each, busy each cycle for as long as the composed chain's own work
per cycle in this run (its cycle p50: publish of step k to its /joint_command, all on one
thread; capped at 90 % of the period). A floor miss is a cycle whose work ends after the next
deadline. The CPU a step costs after its command (the DDS copies for the recorder of `five`,
the composed recorder's thread) is in the CPU column, not in the floor's work.

- hw:       the hardware chain on emulated drives, `scripts/run_hw.sh --emulate --composed
            --timing free-run`: ft_sensor_driver (Net F/T), impedance_controller, ik_resolver,
            servo_bridge and the recorder in one control_chain process, drive_emulator (3 EPOS4s
            on an avic_udp CAN bus, the Net F/T on 127.0.0.1) in its own. A miss is
            a cycle of the period grid with no step (the loop ran late past it: `avic analyze`'s
            cycles_skipped); cycle is servo_bridge's SYNC k -> the command answering step k
            (bridge.LoopStats.command). Also: watchdog trips, the bridge's state at the end and
            the steps the recorder missed.

--recorder (hw only): `inside`, the recorder in control_chain (as run_hw.sh --composed), and/or
`process`, the recorder in a process of its own at nice 10 fed over DDS (AVIC_RECORDER_PROCESS=1),
the layouts alternating within each round. Without --keep, a cell that fails keeps its logs in
a directory of their own (its line names it). --rounds N: the whole table N times, in one run.
--load N: N busy Python loops (`while 1: pass`) beside every cell and floor, started before the
first cell and ended (by PID) after the last. --live (hw only): run_hw.sh --live too, the live
view served on a free port, and a Foxglove client (test/foxglove_ws_client.py, a process of its
own) subscribed to every channel it advertises, from the moment it serves to the run's end; its
cell says how many messages the client got.

Per cell: misses (% of the periods), plant_sim's cycle p50/p99 (publish of step k -> its
/joint_command), CPU per step (every process of the graph, /proc, over the stepping window);
for the floor: misses and wake-up lateness p50/p99, at SCHED_OTHER as plant_sim runs, and with
hw in the modes also at SCHED_FIFO CYCLE_FIFO_PRIORITY holding a CPU latency request of
CYCLE_CPU_LATENCY_US (`floor/fifo`, avic_control.realtime's schedule_fifo and CpuLatency), as
servo_bridge's cycle thread runs (config/servo_bridge.yaml fifo_priority, cpu_latency_us):
beside busy loops, the floor to compare the hw cells with. 250 Hz runs with
sensor.cutoff_hz=100 (the 500 Hz default is above its Nyquist frequency). The floor of a rate
is busy for the work per cycle of the hw chain when that ran (its send and its answer: cycle -
feedback + command - feedback, p50s), else of the composed chain. Prints the table and exits 0
whatever the numbers are (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "test"))

from avic_ros.env import ros_environment  # noqa: E402
from procstat import CpuSampler  # noqa: E402
from ros_processes import NODE_MODULES  # noqa: E402

CHAIN = ("ft_sensor_driver", "impedance_controller", "ik_resolver", "plant_sim")
FLOOR = r"""
import sys, time
from avic_control.realtime import CpuLatency, schedule_fifo
period, work, seconds, priority = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
latency_us = int(sys.argv[5])
said = [schedule_fifo(priority) if priority > 0 else "SCHED_OTHER"]
held = CpuLatency(latency_us) if latency_us >= 0 else None   # held until the process ends
if held is not None:
    said.append(f"CPU latency {latency_us} us" if held.held else "CPU latency refused")
late, misses, n = [], 0, int(seconds / period)
deadline = time.monotonic() + 0.1
for _ in range(n):
    deadline += period
    now = time.monotonic()
    if deadline > now:
        time.sleep(deadline - now)
    woke = time.monotonic()
    late.append(woke - deadline)
    while time.monotonic() - woke < work:
        pass
    misses += time.monotonic() > deadline + period
late.sort()
print(misses, n, late[n // 2], late[int(n * 0.99)], ", ".join(said))
"""


CYCLE_FIFO_PRIORITY = 50
"""servo_bridge's fifo_priority (config/servo_bridge.yaml): the hw cycle thread's SCHED_FIFO priority."""
CYCLE_CPU_LATENCY_US = 0
"""servo_bridge's cpu_latency_us (config/servo_bridge.yaml): the CPU latency request its cycle holds."""


def keep_failed(paths) -> Path:
    """A failed cell's run directories and logs copied out of the bench's temporary directory
    (gone at its end) into a directory of their own, which is returned: a rare failure can be
    read afterwards without --keep."""
    kept = Path(tempfile.mkdtemp(prefix="bench_rates-failed-"))
    for path in paths:
        (shutil.copytree if path.is_dir() else shutil.copy2)(path, kept / path.name)
    return kept


def node_args(exe: str, scenario: str, duration: float, rate: float, out: Path, tag: str,
              composed: bool = False) -> list[str]:
    args = ["--ros-args", "--params-file", str(ROOT / "config" / f"{exe}.yaml"), "-p", f"scenario:={scenario}",
            "-p", f"stop_after_s:={duration}", "-p", f"rate_hz:={rate:.9f}"]
    if rate == 250:
        args += ["-p", 'set:=["sensor.cutoff_hz=100.0"]']
    if exe == "plant_sim":
        args += ["-p", "lockstep:=false"] + (["-p", 'wait_ready:=[""]'] if composed else [])
    if exe == "recorder":
        args += ["-p", f"output:={out / tag}.mcap"]
    return args


def run_graph(mode: str, scenario: str, duration: float, rate: float, out: Path) -> dict:
    """One free-run graph: plant_sim's summary, the graph's CPU per step, others' load."""
    tag = f"{mode}-{rate:g}"
    env = ros_environment(None)
    py = sys.executable
    if mode == "composed":   # the recorder last in the chain, as run_sim.sh --composed
        chain = [py, "-m", "avic_bringup.control_chain"]
        for exe in (*CHAIN, "recorder"):
            chain += ["--node", exe] + node_args(exe, scenario, duration, rate, out, tag, composed=True)
        cmds = {"control_chain": chain}
    else:
        cmds = {exe: [py, "-m", NODE_MODULES[exe]] + node_args(exe, scenario, duration, rate, out, tag)
                for exe in (*CHAIN, "recorder")}
    owner = "control_chain" if mode == "composed" else "plant_sim"
    logs, procs, sampler = {}, {}, CpuSampler().start()
    try:
        for name, cmd in cmds.items():
            logs[name] = out / f"{tag}-{name}.log"
            procs[name] = subprocess.Popen(cmd, env=env, stdout=logs[name].open("w"), stderr=subprocess.STDOUT)
            sampler.watch({name: procs[name].pid})
        t0 = None          # plant_sim released step 0 (seen within 10 ms)
        limit = time.monotonic() + 90 + 3 * duration
        while time.monotonic() < limit and procs[owner].poll() is None:
            text = logs[owner].read_text()
            if t0 is None and "graph complete; running" in text:
                t0 = time.monotonic_ns()
            if "done: {" in text:
                break
            time.sleep(0.01)
        for p in procs.values():
            try:
                p.wait(timeout=max(limit - time.monotonic(), 10))
            except subprocess.TimeoutExpired:
                p.terminate()
                p.wait(10)
    finally:
        sampler.stop()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    match = re.search(r"done: (\{.*\})", logs[owner].read_text())
    if not match or t0 is None:
        raise RuntimeError(f"{tag}: no run summary; {logs[owner]}:\n{logs[owner].read_text()[-1500:]}")
    summary = json.loads(match.group(1))
    win = sampler.window(t0, t0 + round(summary["wall_time_s"] * 1e9))
    steps = max(summary["steps"], 1)
    cpu = {name: p["total"] for name, p in win["procs"].items()}
    return {"summary": summary, "cpu_ms": sum(cpu.values()) * 1e3 / steps,
            "others": win["others_s"] / max(win["wall_s"], 1e-9)}


LIVE_CLIENT = """
import sys
sys.path.insert(0, sys.argv[2])
from foxglove_ws_client import FoxgloveClient
client, count, subscribed = FoxgloveClient(sys.argv[1]), 0, set()
while not client.closed:
    new = [c for cid, c in client.channels.items() if cid not in subscribed]
    if new:
        client.subscribe(new)
        subscribed.update(c.id for c in new)
    count += client.recv(0.1) is not None
print(count)
"""
"""A Foxglove client of the live view (argv: its URL, test/'s path), a process of its own, as a
viewer is: subscribed to each channel as it is advertised, it counts the messages it gets until
the server closes, and prints the count."""


class LiveClient:
    """LIVE_CLIENT on `url`, started now; close() waits for its count."""

    def __init__(self, url: str):
        self.proc = subprocess.Popen([sys.executable, "-c", LIVE_CLIENT, url, str(ROOT / "test")],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def close(self) -> int | None:
        try:
            out, _ = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            return None
        return int(out) if out.strip().isdigit() else None


def run_hw(scenario: str, duration: float, rate: float, out: Path, on_running=None, on_done=None,
           env: dict | None = None, extra: tuple[str, ...] = (), tag: str = "", live: bool = False) -> dict:
    """One free-run run_hw.sh --emulate --composed: its metrics, the bridge's timing and state,
    the recorder's missing steps, and the CPU of its processes per step. on_running({name: pid})
    is called once the drives are enabled, on_done({name: pid}) once the bridge's run is done;
    env: the script's environment (default this process's); extra: more run_hw.sh arguments; tag:
    the end of the run's directory name (hw-RATE-TAG); live: with the live view and a client
    subscribed to all of it (LiveClient)."""
    run = out / f"hw-{rate:g}{tag}"
    cmd = ["bash", str(ROOT / "scripts" / "run_hw.sh"), scenario, "--emulate", "--composed", "--timing", "free-run",
           "--rate", f"{rate:g}", "--duration", f"{duration:g}", "--out", str(run), "--json", *extra]
    if live:
        cmd.append("--live")
        env = {**(env or os.environ), "AVIC_LIVE_PORT": "0"}
    client = None
    if rate == 250:
        cmd += ["--set", "sensor.cutoff_hz=100.0"]
    err = out / f"hw-{rate:g}{tag}.stderr"
    sampler = CpuSampler().start()
    t0 = t1 = None
    try:
        with err.open("w") as stderr:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
            log = run / "control_chain.log"
            while proc.poll() is None:
                pids = {name: int(pid) for name, pid in re.findall(r"started (\w+) \(pid (\d+)\)", err.read_text())}
                text = log.read_text() if log.exists() else ""
                writing = re.search(r"\[recorder\]: recording .* by process (\d+)", text)   # the chain's writer
                if writing:
                    pids["recording"] = int(writing.group(1))
                if live and client is None and (run / "live_view.log").exists():
                    serving = re.search(r"serving (ws://\S+),", (run / "live_view.log").read_text())
                    if serving:
                        client = LiveClient(serving.group(1))
                sampler.watch(pids)
                if t0 is None and "drives enabled" in text:
                    t0 = time.monotonic_ns()
                    if on_running:
                        on_running(pids)
                if t1 is None and "done: {" in text:
                    t1 = time.monotonic_ns()
                    if on_done:
                        on_done(pids)
                time.sleep(0.01)
            stdout = proc.stdout.read()
    finally:
        sampler.stop()
        viewed = client.close() if client is not None else None
    chain = (run / "control_chain.log").read_text()
    timing = re.search(r"timing of the run: (\{.*\})", chain)
    done = re.search(r"done: (\{.*\})", chain)
    recorder = run / "recorder.log"   # the recorder in a process of its own (AVIC_RECORDER_PROCESS=1)
    missing = re.search(r"\[recorder\]: wrote .*; steps missing (\{.*?\})",
                        recorder.read_text() if recorder.exists() else chain)
    if proc.returncode not in (0, 3) or not timing or not done or t0 is None or t1 is None:
        raise RuntimeError(f"run_hw.sh exit {proc.returncode}; {err}:\n{err.read_text()[-1500:]}")
    bridge = ast.literal_eval(done.group(1))
    if proc.returncode == 0:
        recording = json.loads(stdout)["recording"]
    else:   # 3: avic analyze refused the recording (the recorder missed steps): the bridge's count
        recording = {"steps": bridge["commands"], "cycles_skipped": None,
                     "refused": err.read_text().strip().splitlines()[-1]}
    skipped = re.search(r"skipped cycles +(\d+) of (\d+)", err.read_text())   # the bridge's own count
    recording["bridge_skipped"] = (int(skipped.group(1)), int(skipped.group(2))) if skipped else None
    win = sampler.window(t0, t1)
    steps = max(recording["steps"], 1)
    return {"recording": recording, "timing": json.loads(timing.group(1)), "bridge": bridge, "viewed": viewed,
            "recorder_missing": sum(ast.literal_eval(missing.group(1)).values()) if missing else None,
            "cpu_ms": sum(p["total"] for p in win["procs"].values()) * 1e3 / steps,
            "cpu_by_process": {name: {k: v * 1e3 / steps for k, v in p.items()} for name, p in win["procs"].items()}}


def run_floor(rate: float, work_s: float, seconds: float, priority: int = 0, cpu_latency_us: int = -1) -> dict:
    """The floor loop (FLOOR) at `rate`, busy work_s a cycle; priority > 0: at SCHED_FIFO;
    cpu_latency_us >= 0: holding that CPU latency request (avic_control.realtime.CpuLatency)."""
    done = subprocess.run([sys.executable, "-c", FLOOR, repr(1 / rate), repr(work_s), repr(seconds), str(priority),
                           str(cpu_latency_us)], capture_output=True, text=True, timeout=seconds + 60, check=True,
                          cwd=ROOT)
    misses, n, p50, p99, sched = done.stdout.split(maxsplit=4)
    return {"misses": int(misses), "steps": int(n), "late_p50_ms": float(p50) * 1e3, "late_p99_ms": float(p99) * 1e3,
            "work_ms": work_s * 1e3, "sched": sched.strip()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of free-run per cell (default 10)")
    ap.add_argument("--rates", default="1000,500,250")
    ap.add_argument("--modes", default="five,composed,hw")
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--keep", metavar="DIR", help="keep logs and recordings in DIR")
    ap.add_argument("--recorder", default="inside", help="hw: inside (control_chain), process (its own), or both")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--load", type=int, default=0, help="busy Python loops beside the run")
    ap.add_argument("--live", action="store_true", help="hw: with the live view and a Foxglove client subscribed")
    args = ap.parse_args()
    layouts = [r for r in args.recorder.split(",") if r]
    if not layouts or any(r not in ("inside", "process") for r in layouts):
        ap.error("--recorder: inside, process or both")
    if args.rounds < 1 or args.load < 0:
        ap.error("--rounds >= 1, --load >= 0")
    rates = [float(r) for r in args.rates.split(",")]
    modes = [m for m in args.modes.split(",") if m]
    if any(m not in ("five", "composed", "hw") for m in modes) or not modes:
        ap.error("--modes: any of five, composed, hw")
    tmp = None if args.keep else tempfile.TemporaryDirectory()
    out = Path(args.keep or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    load = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.load)]
    try:
        for round_ in range(args.rounds):
            for rate in rates:
                cells = {}
                for mode in modes:
                    for layout in (layouts if mode == "hw" else ("inside",)):
                        cell = mode if layout == "inside" else f"{mode}/proc"
                        env = None if layout == "inside" else {**os.environ, "AVIC_RECORDER_PROCESS": "1"}
                        before = set(out.iterdir())
                        try:
                            cells[cell] = (run_hw(args.scenario, args.duration, rate, out, env=env,
                                                  tag=f"-{layout}-{round_}", live=args.live) if mode == "hw"
                                           else run_graph(mode, args.scenario, args.duration, rate, out))
                        except Exception as exc:  # noqa: BLE001 - a bench prints what it got and goes on
                            kept = "" if tmp is None else f" (its logs kept in {keep_failed(set(out.iterdir()) - before)})"
                            cells[cell] = {"error": f"{type(exc).__name__}: {str(exc)[-800:]}{kept}"}
                hw = next((cells[c]["timing"] for c in ("hw", "hw/proc") if cells.get(c, {}).get("timing")), None)
                if hw:   # the hardware chain's own work a cycle: its send and its answer
                    cycle = hw["cycle_ms_p50"] - 2 * hw["feedback_ms_p50"] + hw["command_ms_p50"]
                else:
                    cycle = next((cells[m]["summary"]["cycle_p50_ms"] for m in ("composed", "five")
                                  if (cells.get(m, {}).get("summary") or {}).get("cycle_p50_ms")), 0.1)
                work = min(cycle * 1e-3, 0.9 / rate)
                cells["floor"] = run_floor(rate, work, args.duration)
                if "hw" in modes:   # the hw chain's cycle thread runs at SCHED_FIFO: its floor too
                    cells["floor/fifo"] = run_floor(rate, work, args.duration, CYCLE_FIFO_PRIORITY,
                                                    CYCLE_CPU_LATENCY_US)
                rows.append((rate, cells))
    finally:
        for busy in load:   # this run's own loops, by PID
            busy.kill()
            busy.wait()
        if tmp is not None:
            tmp.cleanup()
    print(f"free-run, {args.scenario}, {args.duration:g} s a cell, recorder on, {args.load} busy loops beside"
          f"{', hw with the live view and a client' if args.live else ''}; "
          f"misses = periods whose step's command came after the next tick or that had no step (hw: no SYNC; "
          f"floor: cycles whose work ended after the next deadline)")
    print("  rate   mode       misses      cycle p50   p99 ms | CPU ms/step | others (hw: the run's end)")
    for rate, cells in rows:
        for mode in (c for c in cells if not c.startswith("floor")):
            c = cells[mode]
            if "error" in c:
                print(f"  {rate:5.0f}  {mode:9s}  failed: {c['error']}")
                continue
            if mode.startswith("hw"):
                r, t, b = c["recording"], c["timing"], c["bridge"]
                skipped = r["bridge_skipped"]
                bridge = f"{skipped[0] / max(skipped[1], 1) * 100:.2f} %" if skipped else "?"
                if r["cycles_skipped"] is None:
                    print(f"  {rate:5.0f}  {mode:9s}  no analysis ({r['refused'][:100]}); bridge: {bridge} skipped; "
                          f"CPU {c['cpu_ms']:.3f} ms/step, state {b['state']}, {b['watchdog']} watchdog trips, "
                          f"recorder missed {c['recorder_missing']}")
                else:
                    print(f"  {rate:5.0f}  {mode:9s}  {r['cycles_skipped'] / max(r['steps'] + r['cycles_skipped'], 1) * 100:7.2f} %   "
                          f"{t['command_ms_p50']:7.3f} {t['command_ms_p99']:7.3f}  | {c['cpu_ms']:7.3f}     | "
                          f"state {b['state']}, {b['watchdog']} watchdog trips, recorder missed {c['recorder_missing']}"
                          + (f", live client got {c['viewed']} messages" if c["viewed"] is not None else ""))
                print("                   CPU ms/step: " + "; ".join(
                    f"{name} {kinds['total']:.2f} (" + ", ".join(f"{k} {v:.2f}" for k, v in kinds.items()
                                                             if k != "total" and v >= 0.01) + ")"
                    for name, kinds in sorted(c["cpu_by_process"].items(), key=lambda kv: -kv[1]["total"])
                    if kinds["total"] >= 0.01))
                continue
            s = c["summary"]
            periods = max(s["steps"] + s["periods_skipped"], 1)
            print(f"  {rate:5.0f}  {mode:9s}  {(s['deadline_misses'] + s['periods_skipped']) / periods * 100:7.2f} %   "
                  f"{s['cycle_p50_ms'] or float('nan'):7.3f} {s['cycle_p99_ms'] or float('nan'):7.3f}  | "
                  f"{c['cpu_ms']:7.3f}     | load {c['others']:.2f}; {s['deadline_misses']} late, "
                  f"{s['periods_skipped']} periods without a step")
        for name in (c for c in cells if c.startswith("floor")):
            f = cells[name]
            print(f"  {rate:5.0f}  {name:10s} {f['misses'] / f['steps'] * 100:7.2f} %   wake-up late p50 "
                  f"{f['late_p50_ms']:.3f} p99 {f['late_p99_ms']:.3f} ms, {f['work_ms']:.3f} ms busy a cycle, {f['sched']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
