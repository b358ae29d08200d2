"""What `avic hw check` and `avic hw calibrate` share: servo_bridge's parameters, the bus they name,
a canopen network on it and the joint angle a drive reads (pure, no ROS).

`add_bus_arguments` adds the options both take; `Setup.from_args` reads servo_bridge's parameters
as servo_bridge would get them (config/servo_bridge.yaml, then each `--params-file`, then the
options), loads the scenario they name (robot, limits, period) and builds the bridge's own
`hardware.BusConfig` and `hardware.DriveConfig` from them, so the commands see the drives with
exactly the scaling (counts, gear, directions, offsets) and limits servo_bridge uses.

python-can, canopen and the drive modules are imported by the functions that open the bus
(`Setup.bus_config`, `Setup.drive_config`, `open_network`), not at the top: `avic --help` and
the other subcommands start without them (docs/architecture.md, "Imports inside functions").
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from avic_control import yaml_loader
from avic_control.scenario import config_dir, load_scenario, parse_overrides, rate_override

NODE = "servo_bridge"
"""The node whose parameters the commands read."""
SECTIONS = (NODE, "/" + NODE, "/**")
"""The sections of a ROS 2 params file that hold servo_bridge's parameters, in the order applied."""
DEFAULT_SDO_TIMEOUT_S = 0.3
"""An SDO answer later than this is none: a node that does not answer costs one such time-out."""


def default_params_file() -> Path:
    """config/servo_bridge.yaml, the parameters every servo_bridge starts from."""
    return config_dir() / f"{NODE}.yaml"


def _node_ids(text: str) -> list[int]:
    try:
        ids = [int(v, 0) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected node ids 1..127 separated by commas, got {text!r}") from None
    if not ids or not all(1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"expected distinct node ids 1..127 separated by commas, got {text!r}")
    return ids


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The options naming the drives: servo_bridge's parameters, each overridable."""
    g = parser.add_argument_group("the drives (default: servo_bridge's parameters)")
    g.add_argument("--params-file", action="append", default=[], metavar="YAML",
                   help="servo_bridge parameters over config/servo_bridge.yaml (repeatable, later wins), "
                        "as run_hw.sh --params-file takes them")
    g.add_argument("--interface", help="python-can interface (socketcan, pcan, kvaser, slcan, virtual, avic_udp, ...)")
    g.add_argument("--channel", help="python-can channel (can0, PCAN_USBBUS1, an ff11:: group for avic_udp)")
    g.add_argument("--bitrate", type=int, help="CAN bit rate, bit/s (socketcan: the link's, set with ip link)")
    g.add_argument("--udp-port", type=int, help="avic_udp / udp_multicast only: UDP port")
    g.add_argument("--node-ids", type=_node_ids, metavar="ID,ID,...", help="epos4: CANopen node ids, joint 1 first")
    g.add_argument("--profile", choices=("epos4", "myrio"), help="drive profile")
    g.add_argument("--scenario", help="the scenario whose robot (gear, limits) and period apply")
    g.add_argument("--sdo-timeout", type=float, default=DEFAULT_SDO_TIMEOUT_S, metavar="S",
                   help=f"s an SDO answer may take (default {DEFAULT_SDO_TIMEOUT_S})")


def read_params(paths) -> dict:
    """servo_bridge's parameters from the params files `paths`, later ones over earlier ones."""
    params: dict = {}
    for path in paths:
        path = Path(path)
        try:
            doc = yaml_loader.load(path.read_text(), str(path))
        except OSError as exc:
            raise ValueError(f"--params-file {path}: {exc.strerror or exc}") from None
        except yaml_loader.YamlError as exc:
            raise ValueError(f"--params-file {path}: not YAML: {exc.problem}") from None
        doc = doc if isinstance(doc, dict) else {}
        for section in SECTIONS:
            values = (doc.get(section) or {}).get("ros__parameters") if isinstance(doc.get(section), dict) else None
            if isinstance(values, dict):
                params.update(values)
    return params


@dataclass
class Setup:
    """The drives as servo_bridge would run them: its parameters (`params`), the scenario."""

    params: dict
    scenario: object
    sdo_timeout_s: float = DEFAULT_SDO_TIMEOUT_S

    @classmethod
    def from_args(cls, args) -> "Setup":
        """From the options of add_bus_arguments; ValueError naming the value that is wrong."""
        p = read_params([default_params_file(), *args.params_file])
        for key, value in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate),
                           ("udp_port", args.udp_port), ("node_ids", args.node_ids), ("profile", args.profile),
                           ("scenario", args.scenario)):
            if value is not None:
                p[key] = value
        if not (args.sdo_timeout > 0 and args.sdo_timeout <= 10):
            raise ValueError(f"--sdo-timeout must be > 0 and <= 10 s, got {args.sdo_timeout}")
        overrides = parse_overrides(item for item in p.get("set") or [] if item)
        if p.get("rate_hz"):
            overrides.update(rate_override(float(p["rate_hz"])))
        scenario = load_scenario(str(p.get("scenario", "flat")), overrides)
        setup = cls(p, scenario, float(args.sdo_timeout))
        n = setup.joints
        for name in ("directions", "offsets_rad"):
            if p.get(name) and len(p[name]) != n:
                raise ValueError(f"{name}: needs {n} values (one per joint) or [], got {p[name]}")
        ids = p.get("node_ids") or []
        if not all(isinstance(i, int) and 1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
            raise ValueError(f"node_ids: must be distinct integers 1..127, got {ids}")
        return setup

    @property
    def joints(self) -> int:
        return len(self.scenario.robot["arm"]["lengths_m"])

    @property
    def profile(self) -> str:
        return str(self.params.get("profile", "epos4"))

    @property
    def node_ids(self) -> list[int]:
        """The node ids to look at: servo_bridge's node_ids (or --node-ids), else 1..joints.
        More than the arm's joints is allowed here: the ones past the last joint have no scaling."""
        return list(self.params.get("node_ids") or range(1, self.joints + 1))

    def bus_config(self):
        """hardware.BusConfig of the parameters."""
        from avic_hw_bridge.hardware import BusConfig

        p = self.params
        return BusConfig(str(p.get("interface", BusConfig.interface)), str(p.get("channel", BusConfig.channel)),
                         int(p.get("bitrate", BusConfig.bitrate)), int(p.get("udp_port", BusConfig.udp_port)))

    def drive_config(self):
        """hardware.DriveConfig of the parameters (one scaling and limit per joint of the arm), as
        servo_bridge builds it; its node_ids are `node_ids` when there is one per joint."""
        from avic_hw_bridge.hardware import DriveConfig

        p = self.params
        kw = {key: p[key] for key in ("master_node_id", "myrio_base_id", "heartbeat_ms", "heartbeat_timeout_s",
                                      "following_error_rad", "tpdo2_every", "command_timeout_s") if key in p}
        ids = self.node_ids
        return DriveConfig.from_scenario(
            self.scenario, profile=self.profile, node_ids=ids if len(ids) == self.joints else None,
            counts_per_rev=int(p.get("counts_per_rev", 4096)), gear_ratio=p.get("gear_ratio") or None,
            directions=p.get("directions") or None, offsets_rad=p.get("offsets_rad") or None,
            velocity_unit=str(p.get("velocity_unit", "rpm")), rated_torque_mNm=float(p.get("rated_torque_mNm", 93.4)),
            qd_max_rad_s=float(p.get("qd_max_rad_s", 3.0)), **kw)


def open_network(can_bus, node_ids, sdo_timeout_s: float = DEFAULT_SDO_TIMEOUT_S):
    """A connected canopen Network on the opened python-can `can_bus`, with one canopen
    BaseNode402 per node id (the bridge's object dictionary, drives.epos4): (network, nodes).
    Each SDO request waits `sdo_timeout_s` for its answer and is not repeated, so a node that
    does not answer costs one time-out per request. The caller disconnects the network (which
    shuts `can_bus` down)."""
    import canopen
    from canopen.profiles.p402 import BaseNode402

    from avic_hw_bridge.drives.epos4 import build_object_dictionary

    network = canopen.Network(can_bus)
    nodes = []
    for node_id in node_ids:
        node = BaseNode402(node_id, build_object_dictionary(node_id))
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        node.sdo.MAX_RETRIES = 1     # canopen counts the first request: 1 is a single try
        network.add_node(node)
        nodes.append(node)
    network.connect()
    return network, nodes


def position_actual(node, scaling=None) -> tuple[int, float | None]:
    """0x6064 position actual value of `node` (canopen node) by SDO: (increments, joint angle in
    rad through `scaling`, a units.JointScaling; None without one). Raises canopen's SdoError."""
    inc = int(node.sdo[0x6064].raw)
    return inc, None if scaling is None else scaling.inc_to_rad(inc)
