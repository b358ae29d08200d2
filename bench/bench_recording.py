"""MCAP recording throughput and analysis speed (avic_sim/recording/). Prints measured numbers only.

1. Writer: the stack's message mix at 1 kHz (the 11 topics of docs/topics.md, one message each
   per control step), pre-encoded CDR through McapRunWriter.write_serialized as the ROS recorder
   does, then the same through write_message (mcap_ros2's encoder), with the default policy
   (chunk closed every 100 ms of log time, zstd).
2. A synthetic 10-minute run at 1 kHz written by write_run_mcap (the batch path), then analysed:
   series_from_mcap, the RunLog + run_metrics of `avic analyze`, recover, and the decode rate of
   iter_messages (mcap_ros2) for comparison.

    .venv/bin/python bench/bench_recording.py [--minutes 10] [--write-seconds 60] [--dir DIR]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avic_ros.topics import TOPICS  # noqa: E402
from avic_sim.recording.batch import write_run_mcap  # noqa: E402
from avic_sim.recording.reader import iter_messages  # noqa: E402
from avic_sim.recording.recover import recover  # noqa: E402
from avic_sim.recording.schemas import cdr_encoder  # noqa: E402
from avic_sim.recording.series import run_log_from_mcap, series_from_mcap  # noqa: E402
from avic_sim.recording.writer import McapRunWriter  # noqa: E402


def sample_payloads(ns: int) -> dict[str, bytes]:
    """One CDR message per topic, as the nodes publish them (3 joints, base_link frames)."""
    st = {"sec": ns // 10**9, "nanosec": ns % 10**9}
    h = {"stamp": st, "frame_id": "base_link"}
    js = {"header": h, "name": ["joint1", "joint2", "joint3"], "position": [0.1, 0.2, 0.3],
          "velocity": [0.01, 0.02, 0.03], "effort": [1.0, 2.0, 3.0]}
    wrench = {"header": h, "wrench": {"force": {"x": -20.0, "y": 0.1}, "torque": {"z": 0.01}}}
    msgs = {
        "/clock": {"clock": st}, "/joint_states": js,
        "/ft_sensor/raw": {"header": {"stamp": st, "frame_id": "ft_sensor"}, "wrench": wrench["wrench"]},
        "/wrench": wrench, "/commanded_pose": {"header": h, "pose": {"position": {"x": 0.165, "y": 0.1},
                                                                     "orientation": {"w": 1.0}}},
        "/impedance_controller/desired_wrench": {"header": h, "wrench": {"force": {"x": 20.0}}},
        "/impedance_controller/force_error": {"header": h, "vector": {"x": 0.01}},
        "/impedance_controller/psi": {"header": h, "vector": {"x": 0.001}},
        "/impedance_controller/mode": {"data": "contact"},
        "/joint_command": dict(js, effort=[]), "/ik_resolver/manipulability": {"data": 0.06},
    }
    return {t: cdr_encoder(TOPICS[t])(m) for t, m in msgs.items()}, msgs


def bench_writer(out: Path, seconds: float) -> None:
    steps = int(seconds * 1000)
    payloads, msgs = sample_payloads(123_456_789)
    payload_bytes = sum(len(p) for p in payloads.values())
    for mode in ("write_serialized", "write_message"):
        path = out / f"writer_{mode}.mcap"
        n = steps if mode == "write_serialized" else steps // 10
        with McapRunWriter(path) as w:
            for topic, type_name in TOPICS.items():
                w.add_channel(topic, type_name)
            t0, c0 = time.perf_counter(), time.process_time()
            if mode == "write_serialized":
                for k in range(n):
                    ns = k * 1_000_000
                    for topic, data in payloads.items():
                        w.write_serialized(topic, data, ns, ns)
            else:
                for k in range(n):
                    ns = k * 1_000_000
                    for topic, m in msgs.items():
                        w.write_message(topic, m, ns, ns)
            chunks = w.chunks_flushed
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        count = n * len(TOPICS)
        size = path.stat().st_size
        print(f"{mode}: {count} messages ({n / 1000:g} s of log time at 1 kHz, {len(TOPICS)} topics) in "
              f"{wall:.2f} s wall / {cpu:.2f} s CPU")
        print(f"  {count / wall:,.0f} messages/s, {count * payload_bytes / len(TOPICS) / wall / 1e6:.1f} MB/s "
              f"of CDR payload, {size / wall / 1e6:.1f} MB/s to the file; {1e6 * wall / count:.2f} us per message")
        print(f"  at 1 kHz the stack's {len(TOPICS) * 1000} messages/s cost {len(TOPICS) * 1000 * wall / count * 100:.1f} % "
              f"of one core; file {size / 1e6:.1f} MB ({size / (n / 1000) / 1e6:.2f} MB per s of run), "
              f"{chunks} chunks ({chunks / (n / 1000):.1f} per s)")


def synthetic_log(minutes: float):
    from avic_control.scenario import load_scenario
    from avic_sim.run_log import RunLog

    n = int(minutes * 60_000) + 1
    rng = np.random.default_rng(0)
    t = np.arange(n) * 1_000_000 / 1e9
    q = np.array([-0.85, 2.16, 0.39]) + 0.1 * np.sin(t[:, None] * [1.0, 2.0, 3.0])
    cols = {"t": t, "q": q, "qd": rng.normal(size=(n, 3)), "effort": rng.normal(size=(n, 3)), "q_cmd": q + 1e-4,
            "x_c": rng.normal(size=(n, 2)), "wrench": rng.normal(size=(n, 6)) - [20, 0, 0, 0, 0, 0],
            "raw_wrench": rng.normal(size=(n, 6)), "f_d": np.tile([20.0, 0.0], (n, 1)), "psi": rng.normal(size=(n, 2)),
            "mode": np.where(rng.random(n) < 0.99, "contact", "free")}
    kwargs = {"scenario": load_scenario("flat"), "controller": "avic", "ik": "dls", "wall_time_s": 100.0}
    for f in dataclasses.fields(RunLog):  # x, manipulability, f_tool_true, k_e, ...: unused here
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.name in cols:
            kwargs[f.name] = cols[f.name]
        elif f.name not in kwargs and required:
            kwargs[f.name] = np.full(n, np.nan)
    return RunLog(**kwargs)


def timed(fn, *args):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - t0, time.process_time() - c0


def bench_analysis(out: Path, minutes: float) -> None:
    from avic_sim.simulator import run_metrics

    log = synthetic_log(minutes)
    path = out / "synthetic.mcap"
    counts, wall, cpu = timed(write_run_mcap, log, path)
    total = sum(counts.values())
    size = path.stat().st_size
    print(f"synthetic run: {minutes:g} min at 1 kHz, {len(log.t)} steps, {total} messages on {len(counts)} topics, "
          f"{size / 1e6:.0f} MB")
    print(f"  write_run_mcap (batch path): {wall:.1f} s wall / {cpu:.1f} s CPU, {total / wall:,.0f} messages/s")
    series, wall, cpu = timed(series_from_mcap, path)
    rows = len(series["t"])
    print(f"  series_from_mcap (8 topics, one pass): {wall:.2f} s wall / {cpu:.2f} s CPU, "
          f"{rows * 8 / wall:,.0f} messages/s decoded into columns")

    def analyze(p):
        return run_metrics(run_log_from_mcap(p))

    _, wall, cpu = timed(analyze, path)
    print(f"  avic analyze's metrics (series + scenario + kinematics + run_metrics): {wall:.2f} s wall / {cpu:.2f} s CPU")

    def decode(p, limit=200_000):
        k = 0
        for _ in iter_messages(p):
            k += 1
            if k == limit:
                break
        return k

    k, wall, cpu = timed(decode, path)
    print(f"  iter_messages (mcap_ros2 decoder), for comparison: {k / wall:,.0f} messages/s "
          f"(all {total} would take ~{total / (k / wall):.0f} s)")
    cut = out / "cut.mcap"
    with open(path, "rb") as src, open(cut, "wb") as dst:
        dst.write(src.read(size - 4096))  # the summary and the last chunk cut off
    res, wall, cpu = timed(recover, cut, out / "recovered.mcap", True)  # overwrite: --dir may be reused
    print(f"  recover of the truncated file: {res['messages']} messages in {wall:.1f} s wall / {cpu:.1f} s CPU "
          f"({res['messages'] / wall:,.0f} messages/s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the synthetic run (default 10)")
    ap.add_argument("--write-seconds", type=float, default=60.0, help="log time of the writer benchmark")
    ap.add_argument("--dir", help="where to write the files (default: a temporary directory, removed)")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="avic-bench-") as tmp:
        out = Path(args.dir) if args.dir else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        bench_writer(out, args.write_seconds)
        bench_analysis(out, args.minutes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
