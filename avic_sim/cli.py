"""`avic` command line: kinematics, sim, stability, tune-pid, compare, sweep, analyze, recover, replay."""
from __future__ import annotations

import argparse
import math
import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from avic_control import yaml_loader
from avic_control.scenario import build_arm, config_dir, list_scenarios, load_scenario, parse_overrides, rate_override
from avic_control.stability import analyse
from avic_control.timebase import period_ns_at
from avic_ros.env import ros_environment
from avic_ros.progress import phase
from avic_sim import strict_json
from avic_sim import paper_figures
from avic_sim.compare import TRANSITIONS_S, compare, compare_runs
from avic_sim.figures import stability_map_figure, sweep_figures, write
from avic_sim.recording.reader import CorruptChunk, read_metadata
from avic_sim.recording.recover import recover
from avic_sim.recording.series import run_log_from_mcap
from avic_sim.replay import make_plan
from avic_sim.report import write_compare, write_run
from avic_sim.simulator import run, run_metrics


DEFAULT_SCENARIO = "flat"
"""The scenario of every subcommand that takes one, when none is given."""


def _scenario_argument(parser: argparse.ArgumentParser, *flags: str) -> None:
    """Add the scenario argument (args.scenario): the positional SCENARIO, or the option named by
    `flags`; a shipped scenario's name or a YAML file, DEFAULT_SCENARIO when omitted."""
    names, nargs = (flags, {}) if flags else (("scenario",), {"nargs": "?"})
    parser.add_argument(*names, **nargs, default=DEFAULT_SCENARIO, metavar="SCENARIO",
                        help=f"a shipped scenario's name (avic sim --list) or a YAML file "
                             f"(default: {DEFAULT_SCENARIO})")


def _print_json(obj) -> None:
    sys.stdout.write(strict_json.dumps(obj) + "\n")


def _phase(command: str, text: str):
    """What a command is doing, on stderr (stdout stays its output: --json), and every few seconds
    that it still is (progress.phase)."""
    return phase(f"avic {command}", text)


def _overrides(args) -> dict:
    """--set KEY=VALUE (YAML values) plus the shorthand flags."""
    out = parse_overrides(getattr(args, "set", None) or [])
    if getattr(args, "gamma", None) is not None:
        out["avic.gamma"] = [args.gamma, args.gamma]
    if getattr(args, "b", None) is not None:
        out["avic.B"] = [args.b, args.b]
    if getattr(args, "m", None) is not None:
        out["avic.M"] = [args.m, args.m]
    if getattr(args, "xi", None) is not None:
        out["control_period_s"] = args.xi
    if getattr(args, "rate", None) is not None:
        out.update(rate_override(args.rate))
    return out


def _transition_list(text: str) -> tuple:
    """--transitions: comma-separated finite times >= 0 (s); '' for none."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected times in s separated by commas, got {text!r}") from None
    if not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"transition times must be finite and >= 0 s, got {text!r}")
    return values


def _load(args):
    return load_scenario(args.scenario, _overrides(args))


# --- kinematics ------------------------------------------------------------------------------

def cmd_kinematics(args) -> int:
    arm = build_arm(load_scenario(args.scenario))
    q = np.array(args.q, dtype=float)
    if q.size != arm.n:
        raise ValueError(f"the arm has {arm.n} joints, got {q.size} angles")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"joint angles must be finite numbers (rad), got {' '.join(map(str, args.q))}")
    x = arm.fk(q)
    w = arm.manipulability(q)
    out = {"q_rad": q.tolist(), "x_m": float(x[0]), "y_m": float(x[1]),
           "manipulability_m2": w, "manipulability_cm2": w * 1e4}
    if args.json:
        _print_json(out)
    else:
        print(f"x = {x[0]:.6f} m   y = {x[1]:.6f} m   w = {w:.6e} m^2 ({w * 1e4:.2f} cm^2, Table 1's unit)")
    return 0


# --- sim -------------------------------------------------------------------------------------

def _summary(m: dict) -> str:
    f = m["force"]
    lines = [
        f"{m['scenario']} | controller {m['controller']} | ik {m['ik']} | {m['duration_s']:.3f} s at "
        f"{m['control_period_s'] * 1e3:g} ms",
        f"  desired force        {f['desired_N']:.2f} N",
        "  overshoot            " + (", ".join(f"{v:.3f}" for v in f["overshoot_N"]) + " N (after each k_e switch)"
                                     if f["overshoot_N"] else "- (no k_e switch in the run)"),
        "  steady-state error   " + ", ".join(f"{v:+.4f}" for v in f["steady_state_error_N"]) + " N",
        f"  rms force error      {f['rms_error_N']:.4f} N",
        f"  manipulability       mean {m['manipulability']['mean'] * 1e4:.2f} cm^2, "
        f"min {m['manipulability']['min'] * 1e4:.2f} cm^2",
        f"  rms position error   {m['position']['rms_error_m'] * 1e3:.3f} mm (along the surface)",
        f"  contact lost         {m['contact_lost_fraction'] * 100:.2f} % of samples",
    ]
    if m.get("real_time_factor"):
        lines.append(f"  real-time factor     {m['real_time_factor']:.1f}x")
    return "\n".join(lines)


def _wall_clock_steps(status: dict) -> str:
    """The steps of a free-run hardware run (series.wall_clock_status): its loop skips the
    cycles it cannot hold and its chain the steps it cannot answer, which are deadline misses,
    not losses of the recording."""
    return (f"{status['steps']} on the wall clock, {status['cycles_skipped']} cycles of the period skipped, "
            f"{status['steps_unanswered']} steps unanswered (deadline misses)")


def cmd_sim(args) -> int:
    if args.list:
        for name, desc in list_scenarios():
            print(f"{name:10s} {desc}")
        return 0
    sc = _load(args)
    try:
        duration = sc.run_duration(args.duration)
    except ValueError as exc:
        raise ValueError(f"--duration: {exc}") from None
    log = run(sc, args.controller, args.ik, duration=duration, progress=False if args.json else None)
    metrics = run_metrics(log)
    if args.out:
        write_run(log, metrics, Path(args.out))
    if args.json:
        _print_json(metrics)
    else:
        print(_summary(metrics))
        if args.out:
            print(f"  wrote {args.out}/metrics.json, figures and run.mcap")
    return 0


# --- stability -------------------------------------------------------------------------------

def cmd_stability(args) -> int:
    if args.map:
        return _stability_map(args)
    rep = analyse(_load(args)).to_dict()
    if args.json:
        _print_json(rep)
        return 0
    print(f"AVIC update-rate stability, scenario {rep['scenario']}, xi = {rep['xi_s'] * 1e3:g} ms, "
          f"M = {rep['M']}, B = {rep['B']}")
    print("  paper, eq. 51 (Routh-Hurwitz on eq. 48):  gamma < "
          + ", ".join(f"{b:.4f}" for b in rep["paper_bound_eq51"]) + "  (per axis; independent of k_e)")
    print("  discrete loop, ideal servo:               "
          + ", ".join(f"k_e {k} N/m: gamma < {v:.4f}" for k, v in rep["ideal_servo_limit"].items()))
    print("  discrete loop, full plant (implemented):  "
          + ", ".join(f"k_e {k} N/m: gamma < {v:.4f}" for k, v in rep["full_loop_limit"].items()))
    print(f"  actual limit over the stiffness range:    gamma < {rep['actual_limit']:.4f}")
    return 0


def _stability_map(args) -> int:
    from avic_sim.stability_map import stability_map
    from avic_sim.sweep import SweepError, SweepFailure, parse_values

    try:
        gammas = parse_values(args.map_gamma, f"--map-gamma {args.map_gamma!r}")
        bs = parse_values(args.map_b, f"--map-b {args.map_b!r}")
        out = Path(args.out or f"runs/stability-map-{Path(args.scenario).stem}")
        result = stability_map(args.scenario, gammas, bs, out, _overrides(args), workers=args.workers,
                               progress=False if args.json else None)
    except (SweepError, SweepFailure) as exc:
        print(f"avic stability: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, SweepError) else 1
    try:
        with _phase("stability", f"drawing the map into {out / 'stability_map.png'}"):
            path = write(stability_map_figure(result, f"{args.scenario}: measured outcome of each run"),
                         out / "stability_map.png")
    except OSError as exc:   # e.g. a full disk: the table is whole
        print(f"avic stability: error: {exc.filename or out}: {exc.strerror or exc}: no figure; the table holds "
              f"every point", file=sys.stderr)
        return 1
    if args.json:
        _print_json({"gammas": result["gammas"], "bs": result["bs"], "figure": str(path),
                     "outcome": [{"gamma": g, "B": b, "outcome": c} for (g, b), c in result["outcome"].items()],
                     "bounds": [{"B": b, **v} for b, v in result["bounds"].items()]})
        return 0
    print(f"stability map of {args.scenario}: S settled, R ringing (rms force error > 1 N), L contact lost, "
          "- failed; | eq. 51 bound, # the loop's linear limit")
    print("  gamma   " + " ".join(f"{b:>6g}" for b in bs) + "   (B, N s/m)")
    for g in reversed(gammas):
        cells = []
        for b in bs:
            c = {"settled": "S", "ringing": "R", "contact lost": "L"}.get(result["outcome"][(g, b)], "-")
            bound = result["bounds"][b]
            mark = "#" if g >= bound["loop"] else " "
            mark += "|" if g >= bound["paper_eq51"] else " "
            cells.append(f"{c:>4s}{mark}")
        print(f"  {g:<7.4g} " + " ".join(cells))
    print("  limits: " + ", ".join(f"B {b:g}: eq. 51 {v['paper_eq51']:.4f}, loop {v['loop']:.4f}"
                                   for b, v in result["bounds"].items()))
    print(f"figure {path}; table {out / 'sweep.parquet'}")
    return 0


# --- tune-pid --------------------------------------------------------------------------------

def cmd_tune_pid(args) -> int:
    from avic_sim.pid_tuning import tune_pid, tuning_summary, write_gains

    robot_path = Path(args.robot) if args.robot else config_dir() / "robot.yaml"
    robot_cfg = yaml_loader.read(robot_path)
    period_ns = period_ns_at(args.rate)
    gains = tune_pid(robot_cfg, period_ns, progress=not args.json)
    out = Path(args.out) if args.out else robot_path
    write_gains(out, gains, tuning_summary(robot_cfg, gains, period_ns))
    if args.json:
        _print_json(gains)
    else:
        print(yaml.safe_dump({"servo": gains}, sort_keys=False).rstrip())
        print(f"wrote the servo gains to {out}")
    return 0


# --- compare ---------------------------------------------------------------------------------

def cmd_compare(args) -> int:
    sc = _load(args)
    progress = False if args.json else None
    logs = compare_runs(sc, progress)
    res = compare(sc, progress=progress, transitions_s=args.transitions, logs=logs)
    written = write_compare(res, logs, Path(args.plot)) if args.plot else []
    if args.json:
        _print_json(res)
        return 0
    red, gain = res["overshoot_reduction_pct"], res["manipulability_gain_pct"]
    print(f"scenario {res['scenario']}")
    for label, m in res["runs"].items():
        print(f"  {label:18s} overshoot " + ", ".join(f"{v:7.3f}" for v in m["force"]["overshoot_N"])
              + f" N   mean w {m['manipulability']['mean'] * 1e4:7.2f} cm^2")
    verdict = "agrees with" if red["matches_paper"] else "DIFFERS from"
    print(f"overshoot reduction, AVIC vs classical: best {red['best']:.2f} % (per switch: "
          + ", ".join(f"{v:.2f}" for v in red["per_switch"]) + f" %); paper {red['paper']} %: {verdict} the paper")
    verdict = "agrees with" if gain["matches_paper"] else "DIFFERS from"
    print(f"manipulability gain, DLS+SA vs DLS: {gain['mean_index']:.2f} % (mean index); paper "
          f"{gain['paper']} %: {verdict} the paper")
    g = res["table1"]["gain_from_printed_indices"]
    print(f"  Table 1's printed indices give {g['mean_of_row_gains_pct']:.2f} % (mean of row gains), "
          f"{g['gain_of_means_pct']:.2f} % (gain of means)")
    print("Table 1 recomputed (L = arm of this scenario; band = printed angles +- 0.005 rad):")
    print("  row ik      printed (x, y) cm   FK (x, y) cm        |d| cm  in band | index printed  FK      in band")
    for r in res["table1"]["rows"]:
        print(f"  {r['row']:3d} {r['ik']:7s} ({r['printed_xy_cm'][0]:5.1f}, {r['printed_xy_cm'][1]:6.2f})   "
              f"({r['fk_xy_cm'][0]:6.2f}, {r['fk_xy_cm'][1]:6.2f})   {r['position_error_cm']:5.2f}   "
              f"{'yes' if r['position_in_band'] else 'NO ':3s}     | {r['printed_index_cm2']:7.2f}  "
              f"{r['index_cm2']:7.2f}  {'yes' if r['index_in_band'] else 'NO'}")
    pos_ok = sum(r["position_in_band"] for r in res["table1"]["rows"])
    idx_ok = sum(r["index_in_band"] for r in res["table1"]["rows"])
    total = len(res["table1"]["rows"])
    print(f"  positions consistent with the printed angles: {pos_ok}/{total}; indices: {idx_ok}/{total}")
    print("Table 1 against the most the arm can reach over its self-motion (w cm^2; max: at the same tool position):")
    print("  row (x, y) cm        printed DLS  DLS+SA   max | run (nearest sample) DLS  DLS+SA   max")
    for r in res["table1"]["reachable"]:
        print(f"  {r['row']:3d} ({r['printed_xy_cm'][0]:5.1f}, {r['printed_xy_cm'][1]:6.2f})   {r['printed_dls_cm2']:7.2f} "
              f"{r['printed_dls_sa_cm2']:7.2f} {r['max_at_printed_sa_cm2']:7.2f} | {r['dls_cm2']:7.2f} "
              f"{r['dls_sa_cm2']:7.2f} {r['max_at_dls_sa_cm2']:7.2f}")
    if res["transition_study"]:
        print("overshoot per stiffness change with the change ramped over T (0: the paper's step), DLS:")
        print("  T s     classical N          AVIC N               reduction %")
        for row in res["transition_study"]:
            print(f"  {row['transition_s']:<6g}  " + "  ".join(
                ", ".join(f"{v:7.3f}" for v in row[key]).ljust(19) for key in ("classical_N", "avic_N"))
                + "  " + ", ".join(f"{v:6.2f}" for v in row["reduction_pct"]))
    for path in written:
        print(f"wrote {path}")
    return 0


# --- sweep -----------------------------------------------------------------------------------

def cmd_sweep(args) -> int:
    from avic_sim.sweep import Sweep, SweepError, SweepFailure, execute, parse_axis

    try:
        axes = tuple(parse_axis(text) for text in args.grid)
        sweep = Sweep(args.scenario, axes, args.controller, args.ik, parse_overrides(args.set or []))
        out = Path(args.out)
        rows = execute(sweep, out, scheduler=args.scheduler, workers=args.workers, only_stable=args.only_stable,
                       progress=False if args.json else None)
    except (SweepError, SweepFailure) as exc:
        print(f"avic sweep: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, SweepError) else 1
    try:
        with _phase("sweep", f"drawing the figures into {out}"):
            figures = sweep_figures(rows, [(a.key, a.values) for a in axes], out, Path(args.scenario).stem)
    except OSError as exc:   # e.g. a full disk: the table is whole
        print(f"avic sweep: error: {exc.filename or out}: {exc.strerror or exc}: no figures; the table holds "
              f"all {len(rows)} points", file=sys.stderr)
        return 1
    failed = [r for r in rows if r.get("status") != "ok"]
    summary = {"points": len(rows), "failed": len(failed), "unstable": sum(r.get("stable") is False for r in rows),
               "table": str(out / "sweep.parquet"), "csv": str(out / "sweep.csv"),
               "figures": [str(p) for p in figures]}
    if args.json:
        _print_json(summary)
    else:
        print(f"{summary['points']} points ({summary['unstable']} with an unstable gamma, {summary['failed']} failed) "
              f"in {summary['table']} and {summary['csv']}")
        for path in figures:
            print(f"  figure {path}")
        for r in failed[:5]:
            print(f"  {r['point']}: {r['status']}", file=sys.stderr)
    return 1 if failed else 0


# --- analyze, recover (MCAP recordings) ------------------------------------------------------

def _flat(m: dict, prefix: str = "") -> dict:
    """Nested metrics as dotted keys (the identification keys first, as in metrics.json)."""
    out = {}
    for key, value in m.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_cell(v) for v in value) or "-"
    return str(value)


def _diff(a, b) -> str:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return f"{b - a:+.4g}"
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and a:
        return ", ".join(_diff(x, y) for x, y in zip(a, b))
    return ""


def _report_md(runs: list, metrics: list, labels: list, figures: list) -> str:
    """report.md: what was recorded, the metrics (side by side with --compare), the figures."""
    lines = [f"# Run analysis: {' vs '.join(labels)}", ""]
    for (path, log), label in zip(runs, labels):
        run, extra = log.extra.get("run", {}), log.extra
        status = extra["recording"]
        state = "complete" if status["complete"] else "**incomplete**: " + "; ".join(status["notes"])
        stray = f"; {status['stray_note']}" if status["stray_note"] else ""
        lines += [f"**{label}**: `{path}` ({state}, {sum(extra.get('counts', {}).values())} messages{stray})", ""]
        lines += ["| | |", "|---|---|"]
        for key in ("source", "scenario", "controller", "ik", "start_time", "git_commit", "git_dirty",
                    "package_version", "wall_time_s"):
            if run.get(key) not in (None, ""):
                lines.append(f"| {key} | {_cell(run[key])} |")
        if status.get("stamps") == "wall clock":
            lines.append(f"| steps | {_wall_clock_steps(status)} |")
        lines.append("")
    flat = [_flat(m) for m in metrics]
    lines += ["## Metrics", "", "Computed by `compute_metrics` from the recording, as `avic sim` writes "
              "metrics.json (avic_sim/metrics.py defines each).", ""]
    if len(flat) == 1:
        lines += ["| metric | value |", "|---|---|"] + [f"| {k} | {_cell(v)} |" for k, v in flat[0].items()]
    else:
        a, b = flat
        lines += [f"| metric | {labels[0]} | {labels[1]} | difference |", "|---|---|---|---|"]
        for key in list(a) + [k for k in b if k not in a]:
            lines.append(f"| {key} | {_cell(a.get(key))} | {_cell(b.get(key))} | {_diff(a.get(key), b.get(key))} |")
    lines += ["", "## Figures", ""]
    for label, files in figures:
        for f in files:
            if f.suffix == ".png":
                lines.append(f"![{label}: {f.stem}]({f.as_posix()})")
    return "\n".join(lines) + "\n"


def cmd_analyze(args) -> int:
    paths = [Path(args.run)] + ([Path(args.compare)] if args.compare else [])
    runs = []
    for p in paths:
        with _phase("analyze", f"reading {p}"):
            runs.append((p, run_log_from_mcap(p)))
    with _phase("analyze", "computing the metrics"):
        metrics = [run_metrics(log) for _, log in runs]
    names = [p.stem for p in paths]
    if len(set(names)) < len(names):  # e.g. two run.mcap: name them by their directories
        names = [f"{p.parent.name}/{p.stem}" for p in paths]
    labels = [f"{name} ({log.controller}+{log.ik})" for name, (_, log) in zip(names, runs)]
    statuses = [log.extra["recording"] for _, log in runs]
    for (p, _), status in zip(runs, statuses):
        for note in status["notes"] + [status["stray_note"]] * bool(status["stray_note"]):
            print(f"avic analyze: {p}: {note}", file=sys.stderr)
    code = 0 if all(s["complete"] for s in statuses) else 3
    if args.plot:
        out = Path(args.plot)
        with _phase("analyze", f"drawing the figures into {out}"):
            figures = []
            for k, ((p, log), m, label) in enumerate(zip(runs, metrics, labels)):
                sub = out if k == 0 else out / "compare"
                files = write_run(log, m, sub, mcap=False)
                figures.append((label, [f.relative_to(out) for f in files]))
            if len(runs) == 2:
                both = paper_figures.comparison_figure([log for _, log in runs], " vs ".join(labels), labels)
                tracking = paper_figures.write(both, out / "compare_tracking.png")
                figures.append(("both", [tracking.relative_to(out)]))
        (out / "report.md").write_text(_report_md(runs, metrics, labels, figures))
    if args.json:
        printed = [{**m, "recording": s} for m, s in zip(metrics, statuses)]
        _print_json(printed[0] if len(runs) == 1 else {"runs": dict(zip(labels, printed))})
        return code
    for label, m, status in zip(labels, metrics, statuses):
        print(label)
        print(_summary(m))
        if status.get("stamps") == "wall clock":
            print(f"  steps                {_wall_clock_steps(status)}")
    if args.plot:
        print(f"wrote {args.plot}/report.md, metrics.json and figures")
    return code


def cmd_recover(args) -> int:
    try:
        counts = recover(args.broken, args.fixed, overwrite=args.force)
    except FileExistsError as exc:
        print(f"avic recover: error: {exc}; --force overwrites it", file=sys.stderr)
        return 2
    if args.json:
        _print_json(counts)
        return 0
    state = "was truncated" if counts["truncated"] else "was complete"
    last, dropped = counts["last_log_time_ns"], counts["dropped"]
    lost = "" if not dropped["chunks"] else (
        f"; dropped {dropped['chunks']} corrupt chunk{'s' if dropped['chunks'] > 1 else ''} ("
        f"{'an unknown number of' if dropped['messages'] is None else dropped['messages']} messages)")
    print(f"{args.broken} {state}: wrote {args.fixed} with {counts['messages']} messages on "
          f"{len(counts['topics'])} topics ({counts['schemas']} schemas, {counts['channels']} channels, "
          f"{counts['metadata']} metadata records)" + (f"; last message logged at {last} ns" if last else "") + lost)
    for chunk in dropped["corrupt_chunks"]:
        print(f"  dropped: {CorruptChunk(**chunk)}")
    return 0


# --- replay (a recording into a live ROS graph) -------------------------------------------------

def _ros_environment(domain_id: int | None) -> int:
    """Set this process's ROS environment as every avic ROS process has it (loopback-only Fast
    DDS, LOCALHOST discovery; avic_ros.env), before rclpy loads. The domain is the
    live graph's: --domain-id, else ROS_DOMAIN_ID (scripts/run_sim.sh prints the one it drew)."""
    if domain_id is None:
        inherited = os.environ.get("ROS_DOMAIN_ID", "").strip()
        if not inherited.isdigit():
            raise ValueError("give the domain of the graph to replay into: --domain-id N or ROS_DOMAIN_ID=N "
                             "(scripts/run_sim.sh prints the one it uses)")
        domain_id = int(inherited)
    env = ros_environment(domain_id, os.environ)
    for name in set(os.environ) - set(env):
        del os.environ[name]
    os.environ.update(env)
    return domain_id


def _start_live_view(run_path) -> subprocess.Popen:
    """`avic replay --live`: live_view in its own process on this domain (config/live_view.yaml,
    the recording's scenario for the surface), its log on stderr; the replay waits for its
    subscriptions like any consumer's (--discovery-timeout)."""
    scenario = read_metadata(run_path).get("avic_run", {}).get("scenario") or "flat"
    argv = [sys.executable, "-m", "avic_sim.nodes.live_view", "--ros-args", "--params-file",
            str(config_dir() / "live_view.yaml"), "-p", f"scenario:={scenario}", "-p", "stop_after_s:=-1.0"]
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=sys.stderr)


def _stop(process: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM the process we started, SIGKILL it after timeout_s."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def cmd_replay(args) -> int:
    plan = make_plan(args.run, args.topics, args.rate, args.clock, args.wait_for or (), args.timing,
                     args.resend_timeout, args.max_resends, args.discovery_timeout, args.settle, args.out)
    domain = _ros_environment(args.domain_id)
    from avic_sim.nodes.replayer import replay

    what = ", ".join(plan.topics) + (" + /clock" if plan.clock else "")
    how = (f"lockstep, waiting for {', '.join(plan.wait_for)}" + (f", paced at {plan.rate:g}x" if plan.rate else "")
           if plan.lockstep else f"timed by {plan.timing} time at {plan.rate:g}x" if plan.rate else "as fast as possible")
    print(f"avic replay: {args.run} -> ROS_DOMAIN_ID {domain}: {what} ({how})", file=sys.stderr)
    viewer = _start_live_view(args.run) if args.live else None
    try:
        code, stats = replay(plan, progress=not args.no_progress and not args.json)
    finally:
        if viewer is not None:
            _stop(viewer)
    if args.json:
        _print_json({"exit_code": code, **stats})
    elif stats.get("messages"):
        steps = f" in {stats['steps']} steps ({stats['resends']} resends)" if plan.lockstep else ""
        state = "" if stats["complete"] else " (stopped early)" if stats["stopped"] else " (failed)"
        print(f"replayed {stats['messages']} messages{steps} in {stats['wall_time_s']:.3f} s{state}: "
              + ", ".join(f"{t} {n}" for t, n in stats["topics"].items()))
        if args.out:
            print(f"wrote {args.out}")
    return code


def build_parser(extensions=()) -> argparse.ArgumentParser:
    """The avic command's parser; each of `extensions` adds its subcommands to the subparsers
    (the bringup level adds `avic hw`, which this package cannot import)."""
    p = argparse.ArgumentParser(prog="avic", description="Adaptive variable impedance force tracking on a "
                                "redundant planar arm: simulation, analysis and checks against the paper.")
    sub = p.add_subparsers(dest="command", required=True)

    k = sub.add_parser("kinematics", help="forward kinematics and manipulability")
    ksub = k.add_subparsers(dest="what", required=True)
    fk = ksub.add_parser("fk", help="end-effector x, y (m) and manipulability w of joint angles (rad)")
    fk.add_argument("q", nargs="+", type=float, metavar="Q", help="joint angles, rad")
    _scenario_argument(fk, "--scenario")
    fk.add_argument("--json", action="store_true")
    fk.set_defaults(func=cmd_kinematics)

    def scenario_opts(sp):
        _scenario_argument(sp)
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a scenario key, e.g. --set force.desired_N=15 (repeatable)")
        sp.add_argument("--json", action="store_true", help="machine-readable output on stdout")

    s = sub.add_parser("sim", help="run a scenario's closed loop in one process (batch)")
    scenario_opts(s)
    s.add_argument("--list", action="store_true", help="list the shipped scenarios")
    s.add_argument("--controller", choices=("avic", "classical"), default="avic")
    s.add_argument("--ik", choices=("dls", "dls-sa"), default="dls")
    s.add_argument("--duration", type=float, help="simulated time, s (omitted or 0: the scenario's duration_s; "
                   "at most its longest meaningful run, Scenario.max_duration_s)")
    s.add_argument("--out", help="directory for metrics.json, PNG figures and run.mcap (the topics)")
    s.add_argument("--rate", type=float, metavar="HZ", help="control rate: control_period_s = 1/HZ (the "
                   "scenario's unless given; the gamma check uses it)")
    s.add_argument("--gamma", type=float, help="AVIC update rate on both axes; one the check of the discrete loop "
                   "finds unstable at this rate is refused (exit 2)")
    s.add_argument("--b", type=float, help="AVIC initial damping B on both axes, N s/m")
    s.set_defaults(func=cmd_sim)

    st = sub.add_parser("stability", help="gamma bound: paper eq. 51 vs the implemented discrete loop")
    scenario_opts(st)
    st.add_argument("--m", type=float, help="impedance mass M on both axes, kg")
    st.add_argument("--b", type=float, help="impedance damping B on both axes, N s/m")
    st.add_argument("--xi", type=float, help="sampling period xi, s")
    st.add_argument("--rate", type=float, metavar="HZ", help="control rate, Hz: xi = 1/HZ (wins over --xi)")
    st.add_argument("--map", action="store_true", help="run the loop over gamma x B (avic sweep) and draw each "
                    "run's outcome (settled, ringing, contact lost) with eq. 51's bound and the loop's limit")
    st.add_argument("--map-gamma", default="0.02:0.3:15", metavar="START:STOP:N|V1,V2,...", help="--map: gammas")
    st.add_argument("--map-b", default="100,180,260,340,420", metavar="START:STOP:N|V1,V2,...", help="--map: B values")
    st.add_argument("--out", metavar="DIR", help="--map: where the table and the figure go "
                    "(default runs/stability-map-SCENARIO)")
    st.add_argument("--workers", type=int, metavar="N", help="--map: local cluster size, >= 1 (omitted or 0: one "
                    "per core)")
    st.set_defaults(func=cmd_stability)

    t = sub.add_parser("tune-pid", help="tune the joint PID gains by SQP (SLSQP) and write them")
    t.add_argument("--robot", help="robot YAML to start from (default: config/robot.yaml)")
    t.add_argument("--out", help="file to write (default: the robot YAML itself)")
    t.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                   help="control rate the experiments run at (default 1000 Hz, the scenarios' 1 ms)")
    t.add_argument("--json", action="store_true", help="the gains on stdout as JSON")
    t.set_defaults(func=cmd_tune_pid)

    c = sub.add_parser("compare", help="classical vs AVIC, DLS vs DLS+SA, Table 1 - beside the paper's numbers")
    scenario_opts(c)
    c.add_argument("--transitions", type=_transition_list, default=TRANSITIONS_S, metavar="T,T,...",
                   help="also compare the overshoot with every stiffness change ramped over each of these times, s "
                        f"(default {','.join(map(str, TRANSITIONS_S))}; '' for none)")
    c.add_argument("--plot", metavar="DIR", help="write the paper's figures of the comparison (position and force "
                   "tracking, Figs. 6-10 by number and classical vs AVIC; manipulability with Table 1; the arm), "
                   "compare.json and report.md to DIR")
    c.set_defaults(func=cmd_compare)

    w = sub.add_parser("sweep", help="batch runs over a grid of scenario keys (Dask), into a resumable table",
                       description="Batch runs over the product of the --grid axes, on a local Dask cluster "
                                   "(one worker per core, or --workers) or --scheduler, whose address and dashboard "
                                   "link are the first line on stderr; DIR/sweep.parquet and sweep.csv hold a row "
                                   "per point (its values, metrics, gamma stability, status), rewritten as points "
                                   "finish, at most once a second, and at the end or an interruption: a second run "
                                   "with the same arguments resumes. Figures: each metric over one axis, or a "
                                   "heatmap per metric over two.")
    _scenario_argument(w)
    w.add_argument("--grid", action="append", required=True, metavar="KEY=START:STOP:N|KEY=V1,V2,...",
                   help="an axis: a dotted scenario key (or gamma, B, M, transition_s) over N values from START "
                        "to STOP, or over the listed values (repeatable)")
    w.add_argument("--controller", choices=("avic", "classical"), default="avic")
    w.add_argument("--ik", choices=("dls", "dls-sa"), default="dls")
    w.add_argument("--set", action="append", metavar="KEY=VALUE", help="a scenario override for every point")
    w.add_argument("--out", required=True, metavar="DIR", help="where the table and the figures go")
    w.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a running Dask scheduler (refused if it does not "
                   "answer as one; default: a local cluster on 127.0.0.1)")
    w.add_argument("--workers", type=int, metavar="N", help="local cluster size, >= 1 (omitted or 0: one per core; "
                   "not with --scheduler)")
    w.add_argument("--only-stable", action="store_true", help="refuse a grid with a gamma the loop check finds "
                   "unstable (default: run them too, marked)")
    w.add_argument("--json", action="store_true", help="a summary on stdout, no progress bar")
    w.set_defaults(func=cmd_sweep)

    a = sub.add_parser(
        "analyze", help="metrics, figures and a report of a recorded run (MCAP)",
        description="Metrics (as `avic sim` computes them), figures and report.md of a recorded run.\n"
        "A run the file does not hold whole (not closed, a corrupt chunk, ended before its last step,\n"
        "steps missing) is analysed up to where its data ends or stops being valid, and said so on\n"
        "stderr, in report.md and in --json (\"recording\": {\"complete\": false, ...}).\n"
        "Stray messages (stamped for no step of the run, or a step's second, different message) are\n"
        "left out of the analysis and named the same way (\"stray_messages\"); they leave a run complete.\n"
        "Exit codes: 0 a complete run, 3 an incomplete one (the metrics cover only part of it),\n"
        "2 bad input (no such file, a directory, not MCAP, no /wrench).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("run", metavar="RUN.mcap", help="recording: `avic sim --out`'s run.mcap or the ROS recorder's")
    a.add_argument("--json", action="store_true",
                   help="metrics on stdout, as metrics.json, and \"recording\": whether the file holds the whole run")
    a.add_argument("--plot", metavar="DIR", help="write figures, metrics.json and report.md to DIR")
    a.add_argument("--compare", metavar="OTHER.mcap", help="a second run, side by side")
    a.set_defaults(func=cmd_analyze)

    r = sub.add_parser(
        "recover", help="rewrite a truncated (e.g. after kill -9) or damaged recording as a complete MCAP",
        description="Rewrite a recording into a complete, indexed MCAP: up to a truncation, without the\n"
        "chunks that fail their CRC (reported: chunks, messages, time range). FIXED.mcap appears only\n"
        "once complete (written next to it, then renamed); an existing one is kept unless --force.\n"
        "Exit codes: 0 written, 2 bad input (nothing written).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("broken", metavar="BROKEN.mcap")
    r.add_argument("fixed", metavar="FIXED.mcap")
    r.add_argument("--force", action="store_true", help="overwrite FIXED.mcap if it exists")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_recover)

    rp = sub.add_parser(
        "replay", help="republish a recording's messages into a live ROS graph (recorded timing, or lockstep)",
        description="Republish the recorded messages (their CDR bytes, as recorded) into a live ROS graph,\n"
        "e.g. /wrench into a fresh impedance_controller with other gains.\n"
        "  timed (default): each message at its recorded time / RATE;\n"
        "  lockstep (--wait-for): step by step in stamp order, each step sent once the consumer\n"
        "  answered the one before, resent on a timeout: deterministic.\n"
        "Exit codes: 0 done, 1 the consumer did not answer, 2 bad input (a corrupt chunk too, where\n"
        "the replay meets it: it stops there).",
        epilog="examples:\n"
        "  avic replay run.mcap --topics /wrench --clock --wait-for /commanded_pose   # lockstep into a controller\n"
        "  avic replay run.mcap --topics /wrench /joint_states --rate 0.5           # half speed\n"
        "The graph's domain: --domain-id or ROS_DOMAIN_ID; discovery stays on 127.0.0.1\n"
        "(config/fastdds_localhost.xml).", formatter_class=argparse.RawDescriptionHelpFormatter)
    rp.add_argument("run", metavar="RUN.mcap", help="recording: the ROS recorder's or `avic sim --out`'s run.mcap")
    rp.add_argument("--topics", nargs="+", metavar="T",
                    help="topics to replay (default: every recorded one); unknown ones are listed with what the "
                    "file has")
    rp.add_argument("--rate", type=float, metavar="R",
                    help="speed factor: 2 twice as fast, 0 as fast as possible (timed: no flow control). "
                    "Default 1 (timed), 0 with --wait-for (as fast as the consumer answers; R > 0 paces the steps)")
    rp.add_argument("--clock", action="store_true",
                    help="publish /clock from the replayed stamps (before each new stamp), for use_sim_time "
                    "consumers; the recorded /clock is then not replayed")
    rp.add_argument("--wait-for", nargs="+", metavar="TOPIC",
                    help="lockstep: send the next stamp's messages once each TOPIC carried a message stamped "
                    "like this step (or later; an unstamped TOPIC: any new message), e.g. /commanded_pose")
    rp.add_argument("--timing", choices=("wall", "stamp"), default="wall",
                    help="timed: offsets from the wall clock at which the recorder took each message (default) "
                    "or from the header stamps (the simulated time)")
    rp.add_argument("--resend-timeout", type=float, default=0.2, metavar="S",
                    help="lockstep: resend an unanswered step after S s (default 0.2)")
    rp.add_argument("--max-resends", type=int, default=25, metavar="N",
                    help="lockstep: give up (exit 1) after N resends of one step (default 25)")
    rp.add_argument("--discovery-timeout", type=float, default=10.0, metavar="S",
                    help="wait up to S s for the consumer (default 10): a publisher on every --wait-for topic "
                    "(else exit 1) and a subscriber on some replayed topic (lockstep: else exit 1)")
    rp.add_argument("--settle", type=float, default=0.5, metavar="S",
                    help="then start once no match has changed for S s (default 0.5); start the consumer first")
    rp.add_argument("--live", action="store_true",
                    help="also start live_view (config/live_view.yaml): the replay live in Foxglove on "
                    "ws://127.0.0.1:8765, stopped when the replay ends")
    rp.add_argument("--out", metavar="OUT.mcap",
                    help="write what was published and the --wait-for answers (as received) to OUT.mcap, "
                    "with the recording's run metadata: `avic analyze OUT.mcap` reads it as the recorded run")
    rp.add_argument("--domain-id", type=int, metavar="N", help="ROS domain of the live graph (default: ROS_DOMAIN_ID)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    rp.add_argument("--json", action="store_true", help="statistics on stdout as JSON")
    rp.set_defaults(func=cmd_replay)
    for extend in extensions:
        extend(sub)
    return p


EXIT_PIPE_CLOSED = 128 + signal.SIGPIPE
"""A command whose output's reader went away (`avic sim | head -3`) ends quietly with the exit
code a shell gives a program SIGPIPE ended (141)."""


def _reader_gone(stream) -> bool:
    """Whether `stream` is a pipe whose reading end is closed (poll says POLLERR on its writer)."""
    try:
        poll = select.poll()
        poll.register(stream.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (OSError, ValueError):   # no file descriptor (a test's capture), or closed
        return False


def main(argv=None, extensions=()) -> int:
    """The avic command (with the subcommands of `extensions`, see build_parser); its exit code (each subcommand's help says which). A reader of its
    stdout or stderr that goes away ends it quietly (EXIT_PIPE_CLOSED), with no traceback."""
    try:
        try:
            args = build_parser(extensions).parse_args(argv)
            try:
                return args.func(args)
            except (ValueError, FileNotFoundError, KeyError) as exc:
                print(f"avic {args.command}: error: {exc}", file=sys.stderr)
                return 2
        finally:
            sys.stdout.flush()   # here, not at the interpreter's exit, where the error could not be caught
    except BrokenPipeError:
        gone = [stream for stream in (sys.stdout, sys.stderr) if _reader_gone(stream)]
        if not gone:    # a pipe of the command's own (a socket, a child): not the reader's leaving
            raise
        devnull = os.open(os.devnull, os.O_WRONLY)
        for stream in gone:   # what is still buffered for it is dropped at exit, not flushed into the pipe
            os.dup2(devnull, stream.fileno())
        return EXIT_PIPE_CLOSED


if __name__ == "__main__":
    sys.exit(main())
