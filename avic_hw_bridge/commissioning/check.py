"""`avic hw check`: before anything is enabled, what the drives on the bus are and hold, and whether
the bus carries the bridge's cycle (pure, no ROS).

Reads only: SDO uploads of what CiA 301 and CiA 402 define (EPOS4; commissioning.probe says
what, and which values are EPOS4's own), setpoints with no flag set and their feedback (myRIO);
never enables, never moves. Then the bus budget of the bridge's cycle at the rate
(commissioning.budget: the frame formula, the margin and why). Prints a table, or with
`--json` one object:

    {"ok": bool, "profile",
     "nodes": [{"node_id", "joint", "ok", "problems": ["one line", ...], ...what was read}],
     "bus": {"name": "<the bus in words>", "ok", "problems", "load", "feedback_ms", "max_rate_hz",
             "frames", ...: the budget},
     "not_checked": "what the profile's protocol cannot tell" (myRIO only)}

On an emulated bus (NO_BIT_TIME) the budget's problems are notes, unless --bitrate is given.
Exit 0 when every node is ok and the budget holds at the rate, 1 otherwise (or when the bus
cannot be opened), 2 on bad input.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from avic_hw_bridge.commissioning.bus import Setup, add_bus_arguments


NO_BIT_TIME = ("avic_udp", "udp_multicast", "virtual")
"""Emulated buses, which carry any rate: the budget is that of a real bus at the bit rate, a
note and not a problem, unless --bitrate asks for it."""


def _vendor(text: str) -> int | str | None:
    """--vendor-id: an integer, 'maxon' (drives.epos4.MAXON_VENDOR_ID, resolved once the bus opens)
    or 'any' (None)."""
    if text in ("any", "maxon"):
        return None if text == "any" else text
    try:
        value = int(text, 0)
    except ValueError:
        value = -1
    if not 0 <= value <= 0xFFFFFFFF:
        raise argparse.ArgumentTypeError(f"expected a vendor-ID 0x00000000..0xFFFFFFFF or 'any', got {text!r}")
    return value


def _positive(what: str, high: float):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and 0 < value < high):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value
    return parse


def add_parser(hwsub) -> None:
    """Add `avic hw check` to the subparsers of `avic hw`."""
    p = hwsub.add_parser(
        "check", help="read what the drives are and hold, and whether the bus carries the rate (nothing enabled)",
        description="Reads each drive of servo_bridge's parameters, read only (SDO uploads; myRIO: disabled "
        "setpoints): whether it answers, NMT state, identity, device type, versions, error register and history, "
        "PDOs and whether the bridge's fit, heartbeat, position as increments and joint angle within the limits; "
        "then the bus budget at the rate. Never enables, never moves. Exit 0: every node ok and the budget "
        "holds; 1: a problem (each one line); 2: bad input.")
    add_bus_arguments(p)
    p.add_argument("--rate", type=_positive("a rate in Hz > 0", 1e6), metavar="HZ",
                   help="the control rate the budget is checked at (default: servo_bridge's rate_hz, else the "
                        "scenario's period)")
    p.add_argument("--margin", type=_positive("a fraction between 0 and 1", 1.0), default=None, metavar="F",
                   help="the share of the bus kept free (default 0.3: commissioning/budget.py says why)")
    p.add_argument("--vendor-id", type=_vendor, default="maxon", metavar="ID",
                   help="epos4: the vendor-ID 0x1018 must hold (default maxon, 0x000000FB; 'any': any CiA 402 drive)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_check)


def cmd_check(args) -> int:
    setup = Setup.from_args(args)
    from avic_hw_bridge.commissioning import budget, probe

    rate = args.rate or 1e9 / setup.scenario.period_ns
    margin = budget.DEFAULT_MARGIN if args.margin is None else args.margin
    bus_cfg, drive_cfg = setup.bus_config(), setup.drive_config()
    where = bus_cfg.describe()
    n = len(setup.node_ids) if setup.profile == "epos4" else setup.joints
    bitrate = bus_cfg.bitrate
    if bitrate <= 0:
        raise ValueError("bitrate: the budget needs the bus's bit rate (> 0 bit/s), got 0: pass --bitrate")
    report = budget.budget(setup.profile, n, bitrate, rate, margin=margin, tpdo2_every=drive_cfg.tpdo2_every,
                           heartbeat_ms=drive_cfg.heartbeat_ms)
    if bus_cfg.interface in NO_BIT_TIME and args.bitrate is None:
        report = {**report, "ok": True, "problems": [], "notes": [
            f"the {bus_cfg.interface} bus has no bit time, so this is no problem here; on a real bus at {bitrate} "
            f"bit/s: {problem}" for problem in report["problems"]]}
    try:
        can_bus = probe.open_bus(bus_cfg)
        if setup.profile == "epos4":
            nodes = probe.probe_epos4(can_bus, setup, vendor_id=args.vendor_id)
        else:
            nodes = probe.probe_myrio(can_bus, setup)
    except probe.BusFailed as exc:
        print(f"avic hw check: the {where}: {exc}", file=sys.stderr)
        return 1
    ok = all(r["ok"] for r in nodes) and report["ok"]
    result = {"ok": ok, "profile": setup.profile, "nodes": nodes, "bus": {"name": where, **report}}
    if setup.profile == "myrio":
        result["not_checked"] = probe.MYRIO_NOT_CHECKED
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        print(table(result))
    return 0 if ok else 1


def _cell(value) -> str:
    return "-" if value is None else str(value)


def table(result: dict) -> str:
    """The check for people: one row per node, then each problem, then the budget."""
    epos4 = result["profile"] == "epos4"
    head = (["node", "joint", "answers", "NMT (heartbeat)", "heartbeat", "device type", "vendor-ID", "CiA 402 state",
             "position inc", "rad", "limits", "ok"] if epos4 else
            ["joint", "answers", "feedback", "telemetry", "status", "position inc", "rad", "limits", "ok"])
    rows = []
    for r in result["nodes"]:
        pos = r.get("position") or {}
        lim = pos.get("limits_rad")
        position = [_cell(pos.get("inc")), "-" if pos.get("rad") is None else f"{pos['rad']:.4f}",
                    "-" if not lim else ("in " if pos["within"] else "OUT ") + f"[{lim[0]:g}, {lim[1]:g}]"]
        if epos4:
            hb = r.get("heartbeat") or {}
            beat = "-" if not r["answers"] else (
                "off (0x1017 = 0)" if hb.get("producer_ms") == 0 else f"{hb.get('producer_ms')} ms, {hb.get('received')} came")
            rows.append([str(r["node_id"]), _cell(r["joint"]), "yes" if r["answers"] else "NO", _cell(r.get("nmt_state")),
                         beat, _cell(r.get("device_type")), _cell((r.get("identity") or {}).get("vendor_id")),
                         _cell(r.get("cia402_state")), *position, "ok" if r["ok"] else "NO"])
        else:
            rows.append([str(r["joint"]), "yes" if r["answers"] else "NO", f"{r['feedback_frames']}/{r['setpoint_sets']}",
                         str(r["telemetry_frames"]), _cell(r.get("status")), *position, "ok" if r["ok"] else "NO"])
    widths = [max(len(row[i]) for row in [head, *rows]) for i in range(len(head))]
    lines = [f"avic hw check: {result['profile']} on the {result['bus']['name']}"]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in [head, *rows]]
    for r in result["nodes"]:
        who = f"node {r['node_id']}" if epos4 else f"joint {r['joint']}"
        if epos4 and r["answers"]:
            lines.append(f"{who}: " + _details(r))
        lines += [f"{who}: PROBLEM {p}" for p in r["problems"]]
    if "not_checked" in result:
        lines.append(f"not checked: {result['not_checked']}")
    b = result["bus"]
    frames = ", ".join(f"{_count(f)} {f['frame']} ({f['bytes']} B, {f['bits']} bit)" for f in b["frames"])
    lines.append(f"bus budget at {b['rate_hz']:g} Hz, {b['bitrate']} bit/s (worst-case stuffing: {b['frame_bits']}): "
                 f"{frames}; {b['bits_per_cycle']:g} bit per cycle, load {b['load']:.0%} (at most "
                 f"{1 - b['margin']:.0%}), feedback {b['feedback_ms']:.3f} ms after the tick (at most half the period); "
                 + (f"highest rate {b['max_rate_hz']:g} Hz" if b["max_rate_hz"] else "no rate holds"))
    lines += [f"bus: PROBLEM {p}" for p in b["problems"]] + [f"bus: note: {n}" for n in b.get("notes", ())]
    lines.append("ok" if result["ok"] else "NOT ok: " + str(sum(len(r["problems"]) for r in result["nodes"])
                                                           + len(b["problems"])) + " problem(s)")
    return "\n".join(lines)


def _count(frame: dict) -> str:
    if "per_s" in frame:
        return f"{frame['per_s']:g}/s"
    return f"{frame['per_cycle']:g}/cycle"


def _details(r: dict) -> str:
    ident = r.get("identity") or {}
    versions = ", ".join(f"{k} {v!r}" for k, v in (r.get("versions") or {}).items() if v is not None) or "none"
    history = r.get("error_history")
    pdos = "; ".join(f"{name} " + (f"{p['cob_id']} type {p['transmission_type']} "
                                   f"[{' '.join(p['mapping'])}]{'' if p['enabled'] else ' off'}, the bridge's "
                                   + ("fits" if p["bridge_fits"] else "does NOT fit") if p["exists"] else "absent")
                     for name, p in (r.get("pdos") or {}).items())
    return (f"product {_cell(ident.get('product_code'))}, revision {_cell(ident.get('revision'))}, serial "
            f"{_cell(ident.get('serial'))}; versions: {versions}; error register {_cell(r.get('error_register'))}, "
            f"history {'absent' if history is None else len(history)}, EMCY {len(r.get('emcy') or [])}; PDOs: {pdos}")
