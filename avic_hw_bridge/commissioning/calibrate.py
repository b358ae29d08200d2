"""`avic hw calibrate`: each joint's `offsets_rad` and `directions`, measured with nothing enabled.

A drive reports its joint's angle q as encoder increments (units.JointScaling):

    inc = direction * (q - offset_rad) * gear_ratio * counts_per_rev / (2 pi)

so one reading `inc` with the arm held at a known pose q_ref gives the offset,

    offset_rad = q_ref - inc / (direction * gear_ratio * counts_per_rev / (2 pi)),

and a move of the joint by hand in its positive direction (q growing: counterclockwise about the
z axis out of the arm's plane, docs/conventions.md) gives the direction, the sign of the change of
increments. A change of less than MIN_MOVE_RAD at the joint is no move: the calibration stops.

On the bus it only reads: an SDO upload of 0x6064 (position actual value, CiA 402) of each node
id, which a drive answers in NMT PRE-OPERATIONAL (how it boots) and OPERATIONAL (CiA 301). No NMT
command, no PDO, no SYNC, no controlword: no drive is enabled and nothing moves but by hand.

Steps (`run`): the servo_bridge parameters (config/servo_bridge.yaml, then each --params-file,
then the options) give the bus, the node ids, counts_per_rev, gear_ratio and the scenario (its
start pose, the joint limits); the user holds the arm at the pose and confirms, every joint is
read; unless --keep-directions, the user moves each joint (or all at once) a little in its
positive direction and confirms, and the directions follow; the offsets are worked out with those
directions; the result is printed and written as a servo_bridge params file (`calibration_yaml`)
for `scripts/run_hw.sh --calibration FILE`. The offsets hold while the drives keep counting: an
incremental encoder's count starts again at power-up, so power-cycling a drive needs a new
calibration (an absolute encoder, or a homing of the drive, does not).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from avic_control.build import initial_configuration
from avic_hw_bridge.commissioning import bus
from avic_hw_bridge.units import JointScaling

PROG = "avic hw calibrate"
DEFAULT_OUT = Path("runs") / "calibration.yaml"
MIN_MOVE_RAD = 0.01
"""The least change at the joint (0.57 deg, 391 increments through 4096 x 60) that counts as a move
by hand: well above an encoder's count jitter at rest (an increment or two), well below what
"a little" by hand is (a few degrees)."""
EXIT_INTERRUPTED = 130


class CalibrationError(RuntimeError):
    """A failure at run time (a node that does not answer, a joint that did not move): exit 1."""


@dataclass(frozen=True)
class Joint:
    """What calibrate found for one joint."""

    node_id: int
    increments: int             # position actual at the pose
    direction: int
    offset_rad: float
    was_direction: int
    was_offset_rad: float


# --- the arithmetic (module docstring) ----------------------------------------------------------------

def offset_for(increments: int, q_ref: float, scaling: JointScaling) -> float:
    """The offset_rad that makes `scaling` (with its direction) map `increments` to q_ref."""
    return q_ref - increments / scaling.inc_per_rad


def direction_of(change_inc: int, scaling: JointScaling) -> int | None:
    """+1 or -1: the sign of the increments' change of a move in the positive direction; None if
    it is less than MIN_MOVE_RAD at the joint (the joint did not move)."""
    if abs(change_inc) < MIN_MOVE_RAD * abs(scaling.inc_per_rad):
        return None
    return 1 if change_inc > 0 else -1


def calibration_yaml(joints: list[Joint], comment: list[str]) -> str:
    """The servo_bridge params file: offsets_rad (floats, exact) and directions (integers)."""
    offsets = ", ".join(repr(float(j.offset_rad)) for j in joints)
    directions = ", ".join(str(j.direction) for j in joints)
    head = "".join(f"# {line}\n" for line in comment)
    return (f"{head}servo_bridge:\n  ros__parameters:\n    offsets_rad: [{offsets}]\n"
            f"    directions: [{directions}]\n")


# --- the drives and the pose ----------------------------------------------------------------------

def _pose(text: str) -> list[float]:
    try:
        pose = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected joint angles in rad separated by commas, got {text!r}") from None
    if not all(math.isfinite(q) for q in pose):
        raise argparse.ArgumentTypeError(f"expected finite joint angles, got {text!r}")
    return pose


@dataclass(frozen=True)
class Setup:
    """The bus, the drives and the pose of one calibration, from the parameters and the options."""

    bus: object                 # hardware.BusConfig
    drive: object               # hardware.DriveConfig
    sdo_timeout_s: float
    pose: list[float]
    pose_name: str
    scenario_name: str


def setup(args) -> Setup:
    """Setup from args (commissioning.bus reads servo_bridge's parameters); ValueError naming the
    value and what is wrong."""
    b = bus.Setup.from_args(args)
    if b.profile != "epos4":
        raise ValueError(f"profile {b.profile!r}: calibrate reads CiA 402 drives (epos4) only")
    n = b.joints
    if len(b.node_ids) != n:
        raise ValueError(f"node ids {b.node_ids}: need {n}, one per joint of the {n}R arm")
    drive = b.drive_config()
    name = str(b.params.get("scenario", "flat"))
    if args.pose is None:
        pose, pose_name = [float(q) for q in initial_configuration(b.scenario)], f"scenario {name}'s start pose"
    else:
        pose, pose_name = args.pose, "--pose"
        if len(pose) != n:
            raise ValueError(f"--pose {args.pose}: needs {n} joint angles, one per joint")
        for i, (q, lim) in enumerate(zip(pose, drive.limits)):
            if not lim.q_min <= q <= lim.q_max:
                raise ValueError(f"--pose: joint {i + 1} at {q} rad is outside its limits [{lim.q_min}, {lim.q_max}]")
    return Setup(b.bus_config(), drive, b.sdo_timeout_s, pose, pose_name, name)


class Reader:
    """Reads the position actual value of every node id by SDO, and nothing else."""

    def __init__(self, s: Setup):
        self.timeout_s = s.sdo_timeout_s
        self.network, self.nodes = bus.open_network(s.bus.open(), s.drive.node_ids, s.sdo_timeout_s)

    def increments(self) -> list[int]:
        """Each node's 0x6064; CalibrationError naming the nodes that do not answer."""
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        out, silent = [], []
        for node in self.nodes:
            try:
                out.append(bus.position_actual(node)[0])
            except SdoCommunicationError:
                silent.append(node.id)
            except SdoAbortedError as exc:
                raise CalibrationError(f"node {node.id} refused reading 0x6064 position actual value: {exc}") from None
        if silent:
            raise CalibrationError(f"node(s) {', '.join(map(str, silent))} did not answer an SDO read of 0x6064 "
                                   f"within {self.timeout_s} s: power, CAN cable and termination, node id, bit rate "
                                   "(avic hw check)")
        return out

    def close(self) -> None:
        self.network.disconnect()


# --- the command ----------------------------------------------------------------------------------

def _confirm(args, text: str) -> None:
    """Ask on stderr and wait for Enter on stdin (--yes: go on at once)."""
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)
    if args.yes:
        return
    if not sys.stdin.readline():
        raise CalibrationError("stdin closed before the answer (--yes takes the readings without asking)")


def measure(args, s: Setup, reader: Reader) -> list[Joint]:
    """The pose reading, then (unless --keep-directions) the moves by hand; the joints found."""
    scalings = s.drive.scalings
    pose_text = ", ".join(f"{q:.4f}" for q in s.pose)
    _confirm(args, f"move the arm by hand to the pose [{pose_text}] rad ({s.pose_name}), then press Enter")
    at_pose = reader.increments()
    directions = [sc.direction for sc in scalings]
    if not args.keep_directions:
        groups = [list(range(len(scalings)))] if args.all_at_once else [[i] for i in range(len(scalings))]
        before = at_pose
        for group in groups:
            names = "each joint" if len(group) > 1 else f"joint {group[0] + 1}"
            _confirm(args, f"move {names} a little (a few degrees) in its positive direction (q growing: "
                           "counterclockwise about z), then press Enter")
            after = reader.increments()
            for i in group:
                moved = after[i] - before[i]
                d = direction_of(moved, scalings[i])
                if d is None:
                    raise CalibrationError(
                        f"joint {i + 1} (node {s.drive.node_ids[i]}) did not move: {moved} increments, less than "
                        f"{MIN_MOVE_RAD} rad; nothing written")
                directions[i] = d
            before = after
    joints = []
    for i, sc in enumerate(scalings):
        measured = JointScaling(sc.counts_per_rev, sc.gear_ratio, directions[i], 0.0)
        joints.append(Joint(s.drive.node_ids[i], at_pose[i], directions[i], offset_for(at_pose[i], s.pose[i], measured),
                            sc.direction, sc.offset_rad))
    return joints


def report(s: Setup, joints: list[Joint]) -> str:
    """What was found, for people."""
    lines = ["joint  node  increments at pose  direction  offset_rad (was)"]
    for i, j in enumerate(joints):
        was = "" if j.was_direction == j.direction else f" (was {j.was_direction:+d})"
        lines.append(f"{i + 1:<5}  {j.node_id:<4}  {j.increments:<18}  {j.direction:+d}{was:<9}  "
                     f"{j.offset_rad:.6f} ({j.was_offset_rad:.6f})")
    return "\n".join(lines)


def run(args) -> int:
    """`avic hw calibrate`: 0 written, 1 a failure at run time, 2 bad input, 130 Ctrl-C (nothing
    written but on 0)."""
    try:
        return _run(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted: nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED


def _run(args) -> int:
    try:
        s = setup(args)
        out = Path(args.out)
        if out.exists() and not args.force:
            raise ValueError(f"--out {out}: exists (--force replaces it)")
        if out.is_dir():
            raise ValueError(f"--out {out}: a directory, not a file")
    except (ValueError, OSError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    reader = None
    try:
        print(f"{PROG}: reading nodes {', '.join(map(str, s.drive.node_ids))} on the {s.bus.describe()}; "
              "SDO reads only, nothing is enabled", file=sys.stderr, flush=True)
        try:
            reader = Reader(s)
        except Exception as exc:    # python-can's and the OS's ways to say the adapter is not there
            raise CalibrationError(f"cannot open the {s.bus.describe()}: {exc}") from None
        joints = measure(args, s, reader)
        scalings = s.drive.scalings
        comment = [f"{PROG}, {datetime.now(timezone.utc):%Y-%m-%dT%H:%M:%SZ}: at the pose "
                   f"[{', '.join(repr(q) for q in s.pose)}] rad ({s.pose_name}),",
                   f"nodes {s.drive.node_ids} on the {s.bus.describe()};",
                   f"valid with counts_per_rev {scalings[0].counts_per_rev} and gear_ratio {scalings[0].gear_ratio}, "
                   "until a drive is power-cycled.",
                   f"Use: scripts/run_hw.sh {s.scenario_name} --calibration {out}"]
        _write(out, calibration_yaml(joints, comment))
    except CalibrationError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1
    finally:
        if reader is not None:
            reader.close()
    print(report(s, joints))
    print(f"{PROG}: wrote {out}: scripts/run_hw.sh {s.scenario_name} --calibration {out} ...", file=sys.stderr)
    return 0


def _write(out: Path, text: str) -> None:
    """`text` into `out` whole or not at all (a temporary file renamed over it)."""
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, out)
    except OSError as exc:
        raise CalibrationError(f"cannot write --out {out}: {exc.strerror or exc}; nothing written") from None
    finally:
        tmp.unlink(missing_ok=True)


def add_parser(hwsub) -> None:
    """Add `avic hw calibrate` to the subparsers of `avic hw`."""
    c = hwsub.add_parser(
        "calibrate", help="measure offsets_rad and directions with the drives disabled, the arm moved by hand",
        description="With nothing enabled (SDO reads of 0x6064 only), the arm held by hand at a pose gives "
        "each joint's offsets_rad, and a move of each joint in its positive direction its directions; "
        "written as a servo_bridge params file for scripts/run_hw.sh --calibration FILE. "
        "Exit codes: 0 written; 1 a node that does not answer or a joint that did not move (nothing "
        "written); 2 bad input; 130 Ctrl-C (nothing written). docs/hardware.md, section 6.")
    bus.add_bus_arguments(c)
    c.add_argument("--pose", type=_pose, metavar="Q1,Q2,...", help="the pose to hold the arm at, rad per joint "
                   "(default: the scenario's start pose); --pose=-0.6,1.9,0.5 for one that starts with a minus")
    c.add_argument("--keep-directions", action="store_true", help="keep the parameters' directions: no move "
                   "of the joints by hand")
    c.add_argument("--all-at-once", action="store_true", help="move every joint at once, one confirmation "
                   "(default: one joint after the other)")
    c.add_argument("--yes", action="store_true", help="do not wait for Enter: take each reading at once "
                   "(scripts, tests)")
    c.add_argument("--out", default=str(DEFAULT_OUT), metavar="FILE", help=f"the params file to write "
                   f"(default: {DEFAULT_OUT}); never replaced without --force")
    c.add_argument("--force", action="store_true", help="replace --out if it exists")
    c.set_defaults(func=run)
