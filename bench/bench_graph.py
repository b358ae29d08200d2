"""Five-process graph at 1 kHz: lockstep real-time factor and cycle latency, free-run deadline misses,
and where the time goes.

    .venv/bin/python bench/bench_graph.py [--duration 2] [--scenario flat] [--runs LIST] [--no-recorder]
        [--no-trace] [--cprofile NODE] [--ring-steps 2000] [--quiet-wait S] [--keep DIR]

Starts plant_sim, ft_sensor_driver, impedance_controller, ik_resolver and recorder as separate
processes (loopback-only DDS, a private domain), in lockstep and free-running on the wall
clock, and prints what plant_sim measured: cycle = wall time from publishing step k to
receiving the /joint_command of step k (four hops and three nodes' work). Targets (issue):
real-time factor >= 1.0, cycle p99 <= 1 ms, free-run deadline-miss rate <= 0.1 %.

The breakdown, side by side in one run (default --runs lockstep,lockstep-norec,freerun,ring;
about 50 s on the quiet 2-core dev machine, more when other work shares it):
- lockstep-norec: the same graph without the recorder (plant_sim wait_ready:=[""] and wait_for
  without the recorder's subscriptions): the recorder's share of the cycle and of the CPU.
  Not by default: lockstep-idlerec (the recorder under SCHED_IDLE, chrt --idle 0),
  freerun-norec; --no-recorder turns every graph run into its -norec form.
- plant_sim, ft_sensor_driver, impedance_controller and ik_resolver run under
  bench/node_trace.py, which times every callback and every publish call (CLOCK_MONOTONIC,
  shared by the processes; wall and thread CPU) with the step stamp of its message. Each step's
  critical path then splits exactly into node work (callback entry -> the publish that answers
  it) and hops (publish call -> the subscriber's callback entry: conversion, serialization, DDS,
  wake-ups, take + deserialization, executor dispatch). The recorder stays an untraced entry
  point. The tracing costs about 5-8 % of the cycle p50 (measured against --no-trace, which runs
  plain entry points and prints plant_sim's numbers only). Step 0 is left out: plant_sim holds it
  until the recorder is ready.
- CPU per process (Python main thread vs Fast DDS threads) and run-queue wait (runnable, no CPU)
  over the stepping window, from /proc/<pid>/task/*/schedstat (bench/procstat.py), and the CPU
  that other processes of the machine used meanwhile ("others"): the machine is shared, compare
  runs with low "others" (--quiet-wait S waits up to S s for an idle machine before each run).
- ring: bench/ring_graph.py, trivial processes with the graph's topics, types, publish counts and
  /clock subscriptions: typed (the graph's skeleton), raw CDR (no Python message conversion),
  lean (only the 6 messages the loop needs), 2 processes (driver | ft+imp+ik), 1 process (one
  executor): what DDS + rclpy + EventsExecutor cost on this machine, without node work.
  ring+rec (a raw subscriber to every topic) and ring-1cpu (taskset -c 0) on request.
- free-run: the 1 ms timer's tick intervals, and each command's arrival after its step's publish
  against the next tick (the miss definition), from the plant's trace.
--cprofile NODE: also profile one node (thread CPU time) in the first graph run, print its top.
Prints measured numbers and exits 0 whatever they are (2 on bad arguments).
"""
from __future__ import annotations

import argparse
import json
import re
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

SHORT = {"plant_sim": "plant", "ft_sensor_driver": "ft", "impedance_controller": "imp", "ik_resolver": "ik",
         "recorder": "rec"}
NO_RECORDER_WAIT = '["/joint_states=2", "/ft_sensor/raw=1", "/wrench=2", "/commanded_pose=2", "/joint_command=1"]'
RUNS = ("lockstep", "lockstep-norec", "lockstep-idlerec", "freerun", "freerun-norec", "ring", "ring+rec", "ring-1cpu")
RING_VARIANTS = {
    "ring": [("typed, 4 proc", {}), ("raw CDR, 4 proc", {"raw": True}),
             ("typed, 4 proc, lean", {"lean": True}), ("typed, 2 proc", {"groups": "driver|ft,imp,ik"}),
             ("typed, 1 process", {"groups": "driver,ft,imp,ik"})],
    "ring+rec": [("typed, 4 proc + raw rec", {"recorder": True})],
    "ring-1cpu": [("typed, 4 proc, 1 CPU", {"cpus": "0"})],
}
PERIOD_NS = 1_000_000


def run_graph(scenario: str, duration: float, lockstep: bool, recorder: bool, out: Path, tag: str,
              trace: bool = True, cprofile: str | None = None, idle_recorder: bool = False) -> dict:
    """Start the graph, wait for plant_sim; return its summary plus traces and CPU samples."""
    env = ros_environment(None)
    venv_bin = Path(sys.executable).parent
    nodes = [n for n in NODE_MODULES if recorder or n != "recorder"]
    procs, sampler, stopped, logs = {}, CpuSampler().start(), [], []
    try:
        for exe in nodes:
            ros = ["--ros-args", "--params-file", str(ROOT / "config" / f"{exe}.yaml"),
                   "-p", f"scenario:={scenario}", "-p", f"stop_after_s:={duration}"]
            if exe == "recorder":
                ros += ["-p", f"output:={out / tag}.mcap"]
            if exe == "plant_sim":
                ros += ["-p", f"lockstep:={'true' if lockstep else 'false'}"]
                if not recorder:
                    ros += ["-p", 'wait_ready:=[""]', "-p", f"wait_for:={NO_RECORDER_WAIT}"]
            node_env = dict(env)
            if trace and (exe != "recorder" or cprofile in (exe, SHORT[exe])):
                # the recorder stays untraced (its 12 callbacks a step would add the most overhead; its
                # CPU comes from /proc), unless it is the one to profile
                args = [sys.executable, str(ROOT / "bench" / "node_trace.py"), NODE_MODULES[exe]] + ros
                node_env["AVIC_TRACE_OUT"] = str(out / f"{exe}-{tag}.trace.json")
                if cprofile in (exe, SHORT[exe]):
                    node_env["AVIC_TRACE_CPROFILE"] = str(out / f"{exe}-{tag}.cprofile.txt")
            else:
                args = [str(venv_bin / exe)] + ros
            if exe == "recorder" and idle_recorder:
                args = ["chrt", "--idle", "0"] + args  # SCHED_IDLE: runs only on a CPU nothing else wants
            logs.append(open(out / f"{exe}-{tag}.log", "w"))
            procs[exe] = subprocess.Popen(args, env=node_env, stdout=logs[-1], stderr=subprocess.STDOUT)
            sampler.watch({exe: procs[exe].pid})
        try:
            procs["plant_sim"].wait(timeout=60 + 20 * duration)  # RTF > 0.05 plus start-up
        except subprocess.TimeoutExpired:
            for p in procs.values():
                p.terminate()
            time.sleep(2)
            tails = {exe: (out / f"{exe}-{tag}.log").read_text()[-600:] for exe in procs}
            raise RuntimeError(f"plant_sim did not finish in {60 + 20 * duration:g} s; log tails: {tails}") from None
        deadline = time.monotonic() + 10.0
        for exe, p in procs.items():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                # e.g. free-run: a node whose last step was dropped from a full queue never sees the
                # end; SIGTERM makes run() return (and node_trace write its trace)
                stopped.append(SHORT[exe])
                p.terminate()
        for p in procs.values():
            p.wait(timeout=10)
    finally:
        sampler.stop()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        for log in logs:
            log.close()
    text = (out / f"plant_sim-{tag}.log").read_text()
    match = re.search(r"done: (\{.*\})", text)
    if not match:
        raise RuntimeError(f"plant_sim reported no summary:\n{text[-2000:]}")
    res = {"summary": json.loads(match.group(1)), "sampler": sampler, "traces": {}, "cprofile": None,
           "stopped": stopped}
    for exe in nodes:
        path = out / f"{exe}-{tag}.trace.json"
        if path.is_file():
            res["traces"][exe] = Trace(json.loads(path.read_text()))
        prof = out / f"{exe}-{tag}.cprofile.txt"
        if prof.is_file():
            res["cprofile"] = (exe, prof.read_text())
    return res


class Trace:
    """One node's events from node_trace.py, indexed by (topic, stamp)."""

    def __init__(self, data: dict):
        ev = np.array(data["events"], dtype=np.int64).reshape(-1, 6)
        self.kind, self.index, self.t_in, self.t_out, self.stamp, self.cpu = ev.T
        self.subs, self.timers, self.pubs = data["subs"], data["timers"], data["pubs"]

    def _mask(self, kind: int, name: str) -> np.ndarray:
        names = (self.subs, self.timers, self.pubs)[kind]
        idx = [i for i, n in enumerate(names) if n == name or (kind == 1 and n.startswith(name))]
        return (self.kind == kind) & np.isin(self.index, idx)

    def first(self, kind: int, name: str, stamps: np.ndarray, field: str = "t_in") -> np.ndarray:
        """The first event of `name` for each stamp (NaN where none)."""
        m = self._mask(kind, name)
        s, t = self.stamp[m], getattr(self, field)[m]
        order = np.lexsort((t, s))
        s, t = s[order], t[order]
        u, first = np.unique(s, return_index=True)
        pos = np.searchsorted(u, stamps)
        pos = np.clip(pos, 0, max(len(u) - 1, 0))
        ok = (len(u) > 0) & (u[pos] == stamps) if len(u) else np.zeros(len(stamps), bool)
        outv = np.full(len(stamps), np.nan)
        outv[ok] = t[first[pos[ok]]]
        return outv

    def callback_containing(self, t: np.ndarray) -> np.ndarray:
        """Entry time of the subscription/timer callback that was running at each instant t."""
        m = self.kind != 2
        t_in, t_out = self.t_in[m], self.t_out[m]
        order = np.argsort(t_in)
        t_in, t_out = t_in[order], t_out[order]
        i = np.searchsorted(t_in, t, side="right") - 1
        outv = np.full(len(t), np.nan)
        good = (i >= 0) & ~np.isnan(t)
        ii = i[good]
        inside = t_out[ii] >= t[good]
        vals = np.where(inside, t_in[ii], np.nan)
        outv[good] = vals
        return outv

    def per_step(self, t0: float, t1: float, steps: int) -> dict:
        """Callback and publish wall and thread-CPU time per step inside [t0, t1]."""
        inw = (self.t_in >= t0) & (self.t_in <= t1)
        dur, cpu = (self.t_out - self.t_in) / 1e6, self.cpu / 1e6
        cb = inw & (self.kind != 2)
        pub = inw & (self.kind == 2)
        return {"callbacks": cb.sum() / steps, "cb_ms": dur[cb].sum() / steps, "cb_cpu_ms": cpu[cb].sum() / steps,
                "pubs": pub.sum() / steps, "pub_ms": dur[pub].sum() / steps, "pub_cpu_ms": cpu[pub].sum() / steps}


def q(a, p) -> float:
    a = np.asarray(a, float)
    a = a[~np.isnan(a)]
    return float(np.percentile(a, p)) if a.size else float("nan")


def critical_path(res: dict) -> dict | None:
    """Per-step segments of the cycle (ms arrays), from the traces of one lockstep run."""
    tr = res["traces"]
    if not all(n in tr for n in ("plant_sim", "ft_sensor_driver", "impedance_controller", "ik_resolver")):
        return None
    steps = res["summary"]["steps"]
    s = np.arange(steps, dtype=np.int64) * PERIOD_NS
    pl, ft, imp, ik = tr["plant_sim"], tr["ft_sensor_driver"], tr["impedance_controller"], tr["ik_resolver"]
    t0 = pl.first(2, "/clock", s)
    t2 = ft.first(2, "/wrench", s)
    t1 = ft.callback_containing(t2)
    t3 = imp.first(0, "/wrench", s)
    t4 = imp.first(2, "/commanded_pose", s)
    t5 = ik.first(0, "/commanded_pose", s)
    t6 = ik.first(2, "/joint_command", s)
    t7 = pl.first(0, "/joint_command", s)
    ms = lambda a, b: (b - a) / 1e6  # noqa: E731
    seg = {"plant>ft": ms(t0, t1), "ft": ms(t1, t2), "ft>imp": ms(t2, t3), "imp": ms(t3, t4),
           "imp>ik": ms(t4, t5), "ik": ms(t5, t6), "ik>plant": ms(t6, t7)}
    seg["cycle"] = ms(t0, t7)
    seg["plant"] = np.append(ms(t7[:-1], t0[1:]), np.nan)  # command k -> publish of step k+1
    # publish calls on the path (Python -> C, CDR, DDS write) vs delivery to the subscriber's callback
    pub = (ms(pl.first(2, "/clock", s), pl.first(2, "/ft_sensor/raw", s, "t_out"))
           + ms(t2, ft.first(2, "/wrench", s, "t_out")) + ms(t4, imp.first(2, "/commanded_pose", s, "t_out"))
           + ms(t6, ik.first(2, "/joint_command", s, "t_out")))
    seg["pub_calls"] = pub
    # step 0 is held until the recorder is ready (plant_sim wait_ready): the run starts at step 1
    seg = {k: v[1:] for k, v in seg.items()}
    seg["window"] = (t0[1], np.nanmax(t7), steps - 1)
    return seg


def cpu_table(res: dict, window) -> dict:
    t0, t1, steps = window
    win = res["sampler"].window(int(t0), int(t1))
    rows = {}
    for exe, kinds in win["procs"].items():
        tr = res["traces"].get(exe)
        per = tr.per_step(t0, t1, steps) if tr else {}
        dds = sum(v for k, v in kinds.items() if k.startswith("dds"))
        rows[exe] = {**per, "cpu_main_ms": kinds.get("main", 0.0) * 1e3 / steps, "cpu_dds_ms": dds * 1e3 / steps,
                     "cpu_ms": kinds["total"] * 1e3 / steps,
                     "wait_main_ms": win["wait"][exe].get("main", 0.0) * 1e3 / steps,
                     "wait_ms": sum(win["wait"][exe].values()) * 1e3 / steps}
    return {"rows": rows, "wall_s": win["wall_s"], "ours_cpus": sum(k["total"] for k in win["procs"].values())
            / win["wall_s"], "others_cpus": win["others_s"] / win["wall_s"], "ncpu": win["machine_cpus"]}


def freerun_analysis(res: dict, duration: float) -> dict | None:
    pl = res["traces"].get("plant_sim")
    if pl is None:
        return None
    steps = res["summary"]["steps"]
    m = pl._mask(1, "PlantSim.tick")
    ticks = np.sort(pl.t_in[m])
    n_expected = int(round(duration / 1e-3)) + 1
    ds = np.arange(1, steps, dtype=np.int64) * PERIOD_NS  # step 0 may be held (wait_ready)
    pub = pl.first(2, "/clock", ds)
    valid = ~np.isnan(pub)
    last = np.nanmax(pub) if valid.any() else 0
    ticks_run = ticks[(ticks >= np.nanmin(pub)) & (ticks <= last)] if valid.any() else ticks
    iv = np.diff(ticks_run) / 1e6
    tick_dur = ((pl.t_out - pl.t_in)[m]) / 1e6
    cmd = pl.first(0, "/joint_command", ds)
    lat = (cmd - pub) / 1e6
    nxt_i = np.searchsorted(ticks, pub, side="right")
    nxt = np.where(nxt_i < len(ticks), ticks[np.minimum(nxt_i, len(ticks) - 1)].astype(float), np.nan)
    arrived = ~np.isnan(cmd) & valid
    on_time = arrived & (cmd < nxt)
    n = int(valid.sum())
    span = (np.nanmax(pub) - np.nanmin(pub)) / 1e9 if n > 1 else float("nan")
    return {"intervals": iv, "tick_ms": tick_dur, "latency": lat[valid], "published": n,
            "arrived": int(arrived.sum()), "on_time": int(on_time.sum()), "steps_counted": steps,
            "expected_steps": n_expected, "ticks_total": len(ticks), "rtf": (n - 1) * 1e-3 / span,
            "answered_per_s": int(arrived.sum()) / span}


def wait_quiet(max_s: float, idle_cpus: float = 0.1) -> None:
    """Wait (up to max_s) until the machine's busy CPUs over 0.5 s drop below idle_cpus."""
    from procstat import HZ, _read_machine
    deadline = time.monotonic() + max_s
    while time.monotonic() < deadline:
        b0, t0 = _read_machine()
        time.sleep(0.5)
        b1, t1 = _read_machine()
        if (b1 - b0) / HZ / 0.5 < idle_cpus:
            return


def fmt(v, d=3):
    return "   -  " if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{d}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per graph run (default 2)")
    ap.add_argument("--scenario", default="flat")
    ap.add_argument("--runs", default="lockstep,lockstep-norec,freerun,ring",
                    help=f"comma-separated, from {', '.join(RUNS)}")
    ap.add_argument("--no-recorder", action="store_true", help="graph runs without the recorder only")
    ap.add_argument("--no-trace", action="store_true", help="plain entry points: no callback timing")
    ap.add_argument("--cprofile", metavar="NODE", help="also cProfile this node (e.g. plant_sim or ik) in the "
                    "first graph run and print its top functions (inflates that run's times)")
    ap.add_argument("--ring-steps", type=int, default=2000, help="measured steps per ring run")
    ap.add_argument("--keep", metavar="DIR", help="keep logs, traces and recordings in DIR")
    ap.add_argument("--quiet-wait", type=float, default=0.0, metavar="S",
                    help="before each run wait up to S s for the machine to be idle (< 0.1 CPU busy over 0.5 s); "
                    "the load of other processes during each run is printed either way")
    args = ap.parse_args()
    runs = [r.strip() for r in args.runs.split(",") if r.strip()]
    bad = [r for r in runs if r not in RUNS]
    if bad:
        ap.error(f"unknown run(s) {bad}; choose from {RUNS}")
    if args.no_recorder:
        runs = [r if r.startswith("ring") else r.split("-")[0] + "-norec" for r in runs]
        runs = list(dict.fromkeys(runs))

    results, rings = {}, {}
    tmp = None if args.keep else tempfile.TemporaryDirectory()
    out = Path(args.keep or tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    try:
        profiled = False
        for r in runs:
            if r.startswith("ring"):
                from ring_graph import run_ring
                for name, kw in RING_VARIANTS[r]:
                    wait_quiet(args.quiet_wait)
                    sampler, t_run = CpuSampler().start(), time.monotonic()
                    try:
                        rings[name] = run_ring(args.ring_steps, cpu_sampler=sampler, **kw)
                    except Exception as exc:  # noqa: BLE001
                        rings[name] = {"error": f"{type(exc).__name__}: {exc}"}
                    finally:
                        sampler.stop()
                    rings[name]["elapsed_s"] = time.monotonic() - t_run
                    if "t0_ns" in rings[name]:
                        win = sampler.window(rings[name]["t0_ns"], rings[name]["t1_ns"])
                        rings[name]["cpu_ms"] = sum(p["total"] for p in win["procs"].values()) * 1e3 / args.ring_steps
                        rings[name]["others"] = win["others_s"] / win["wall_s"]
                        rings[name]["wait_ms"] = sum(sum(w.values()) for w in win["wait"].values()) * 1e3 / \
                            args.ring_steps
                continue
            wait_quiet(args.quiet_wait)
            t_run = time.monotonic()
            try:
                results[r] = run_graph(args.scenario, args.duration, lockstep=r.startswith("lockstep"),
                                       recorder=not r.endswith("-norec"), out=out, tag=r, trace=not args.no_trace,
                                       cprofile=None if profiled else args.cprofile,
                                       idle_recorder=r.endswith("-idlerec"))
                profiled = profiled or bool(args.cprofile)
                results[r]["elapsed_s"] = time.monotonic() - t_run
            except Exception as exc:  # noqa: BLE001 - a bench prints what it got and goes on
                print(f"{r}: failed: {type(exc).__name__}: {str(exc)[-3000:]}")
    finally:
        if tmp is not None:
            tmp.cleanup()
    try:
        report(results, rings, args, time.monotonic() - t_start)
    except Exception:  # noqa: BLE001 - print the traceback, still exit 0 (a bench, not a test)
        import traceback
        traceback.print_exc(file=sys.stdout)
    return 0


def report(results: dict, rings: dict, args, elapsed: float) -> None:
    trace = "each node under bench/node_trace.py" if not args.no_trace else "untraced entry points"
    print(f"graph: {args.scenario}, {args.duration:g} s simulated per run at 1 kHz, {trace}; "
          f"targets: RTF >= 1.0, cycle p99 <= 1 ms, free-run misses <= 0.1 %")
    print("  run             RTF (trace)  cycle p50    p99    min ms | misses   | CPU ms/step | CPUs busy: ours + "
          "others | wall s")
    cps, cpus = {}, {}
    for r, res in results.items():
        sm = res["summary"]
        seg = critical_path(res) if r.startswith("lockstep") else None
        window = seg["window"] if seg else None
        if r.startswith("freerun") and res["traces"].get("plant_sim"):
            pl = res["traces"]["plant_sim"]
            pub = pl.first(2, "/clock", np.arange(sm["steps"], dtype=np.int64) * PERIOD_NS)[1:]
            window = (np.nanmin(pub), np.nanmax(pub), int((~np.isnan(pub)).sum()))
        cps[r] = seg
        cpu = cpu_table(res, window) if window else None
        cpus[r] = cpu
        miss = f"{sm['deadline_misses'] / max(sm['steps'], 1) * 100:6.2f} %" if r.startswith("freerun") else "   -    "
        cmin = fmt(q(seg["cycle"], 0)) if seg else "   -  "
        rtf_tr = float("nan")
        if window and window[2] > 1:
            intervals = window[2] if seg else window[2] - 1  # lockstep: step 1 .. command of the last step
            rtf_tr = intervals * 1e-3 / ((window[1] - window[0]) / 1e9)
        cpu_s = (f"{sum(v['cpu_ms'] for v in cpu['rows'].values()):11.3f} | {cpu['ours_cpus']:.2f} + "
                 f"{cpu['others_cpus']:.2f} of {cpu['ncpu']}       ") if cpu else \
            "       -    |        -               "
        print(f"  {r:14s} {fmt(sm['real_time_factor'])} ({fmt(rtf_tr)})  {fmt(sm['cycle_p50_ms'])} "
              f"{fmt(sm['cycle_p99_ms']):>8s} "
              f"{cmin} | {miss} | {cpu_s} | {res.get('elapsed_s', 0):5.1f}"
              + (f"  ({', '.join(res['stopped'])}: SIGTERM, never saw the last step)" if res["stopped"] else ""))
    print("  (RTF, cycle p50/p99, misses: plant_sim's summary; RTF (trace), min, CPU: the traces and /proc over the "
          "stepping window, step 0 to the last step)")
    segs = [(r, s) for r, s in cps.items() if s is not None]
    if segs:
        keys = ["plant>ft", "ft", "ft>imp", "imp", "imp>ik", "ik", "ik>plant", "cycle", "plant"]
        print("lockstep critical path per step, ms p50/p99 (A>B: A's publish call -> B's callback entry = "
              "publish + DDS + wake-up + take; B: B's callback entry -> its answer's publish; plant: command k -> "
              "publish of k+1)")
        print("  " + " " * 15 + "".join(f"{k:>11s}" for k in keys))
        for r, sg in segs:
            print(f"  {r:15s}" + "".join(f"{fmt(q(sg[k], 50), 2):>5s}/{fmt(q(sg[k], 99), 2):<5s}" for k in keys))
        for r, sg in segs:
            hops = sum(q(sg[k], 50) for k in ("plant>ft", "ft>imp", "imp>ik", "ik>plant"))
            work = sum(q(sg[k], 50) for k in ("ft", "imp", "ik"))
            print(f"  {r}: p50 sums: 4 hops {hops:.3f} ms (publish calls on the path {q(sg['pub_calls'], 50):.3f}), "
                  f"node work {work:.3f} ms, plant step {q(sg['plant'], 50):.3f} ms; "
                  f"1 ms / (p50 cycle + plant step) = RTF {1 / (q(sg['cycle'], 50) + q(sg['plant'], 50)):.2f}")
    for r, cpu in cpus.items():
        if cpu is None or not r.startswith("lockstep"):
            continue
        print(f"per node per step, {r}: wall / thread CPU inside callbacks and publish calls (traces); process CPU "
              "of the main thread and of Fast DDS's threads, and time runnable but waiting for a CPU (schedstat)")
        print("  node  cb/step  cb wall   cb CPU  pub/step pub wall  pub CPU | CPU main    DDS  total | run-queue wait")
        for exe, v in cpu["rows"].items():
            print(f"  {SHORT[exe]:5s} {fmt(v.get('callbacks'), 1):>7s} {fmt(v.get('cb_ms')):>8s} "
                  f"{fmt(v.get('cb_cpu_ms')):>8s} {fmt(v.get('pubs'), 1):>9s} {fmt(v.get('pub_ms')):>8s} "
                  f"{fmt(v.get('pub_cpu_ms')):>8s} | {v['cpu_main_ms']:8.3f} {v['cpu_dds_ms']:6.3f} "
                  f"{v['cpu_ms']:6.3f} |"
                  f" {v['wait_ms']:8.3f}")
        tot = {k: sum(v.get(k) or 0 for v in cpu["rows"].values()) for k in ("cb_ms", "cb_cpu_ms", "cpu_ms", "wait_ms")}
        print(f"  all   callbacks {tot['cb_ms']:.3f} ms wall / {tot['cb_cpu_ms']:.3f} ms CPU; processes "
              f"{tot['cpu_ms']:.3f} ms CPU + {tot['wait_ms']:.3f} ms run-queue wait per 1 ms step "
              f"({cpu['ncpu']} CPUs give {cpu['ncpu']:.0f} ms per step)")
    if rings:
        print(f"transport only, bench/ring_graph.py ({args.ring_steps} lockstep steps; trivial nodes with the graph's "
              "topics, types, publishes and /clock subscriptions; lean = the 6 messages the loop needs)")
        for name, rr in rings.items():
            if "error" in rr:
                print(f"  {name:24s} failed: {rr['error'][-300:]}")
                continue
            print(f"  {name:24s} RTF {rr['rtf']:.3f}  cycle p50 {rr['p50_ms']:.3f}  p99 {rr['p99_ms']:.3f} ms | "
                  f"CPU {rr.get('cpu_ms', float('nan')):.3f} + run-queue wait {rr.get('wait_ms', float('nan')):.3f} "
                  f"ms/step | others {rr.get('others', float('nan')):.2f} CPUs | {rr['elapsed_s']:4.1f} s")
    for r, res in results.items():
        if not r.startswith("freerun"):
            continue
        fr = freerun_analysis(res, args.duration)
        if fr is None:
            continue
        iv, lat = fr["intervals"], fr["latency"]
        sm = res["summary"]
        print(f"{r}: 1 ms wall-clock timer: tick interval p50 {q(iv, 50):.3f} p99 {q(iv, 99):.3f} max "
              f"{np.max(iv) if iv.size else 0:.1f} ms, {np.mean(iv > 1.5) * 100 if iv.size else 0:.1f} % > 1.5 ms; "
              f"tick callback p50 {q(fr['tick_ms'], 50):.3f} p99 {q(fr['tick_ms'], 99):.3f} ms; RTF over the "
              f"{fr['published']} real steps {fr['rtf']:.3f}")
        print(f"{r}: command of step k arrived p50 {q(lat, 50):.3f} p99 {q(lat, 99):.3f} min {q(lat, 0):.3f} ms after "
              f"step k's publish; {fr['arrived']} of {fr['published']} steps answered ({fr['answered_per_s']:.0f}/s), "
              f"{fr['on_time']} ({fr['on_time'] / max(fr['published'], 1) * 100:.1f} %) before the next tick")
        print(f"{r}: plant_sim's summary counts {sm['steps']} steps and {sm['deadline_misses']} misses for "
              f"{fr['expected_steps']} steps")
    for res in results.values():
        if res.get("cprofile"):
            exe, text = res["cprofile"]
            lines = [ln for ln in text.splitlines() if ln.strip()]
            start = next((i for i, ln in enumerate(lines) if "ncalls" in ln), 0)
            print(f"cProfile of {exe}, thread CPU time over the whole process life (start-up included; "
                  "the profiler inflates it):")
            for ln in lines[start:start + 16]:
                print("  " + ln[:160])
    print(f"bench_graph: {elapsed:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
