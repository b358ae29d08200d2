"""Assembly of the bridge side from configuration: python-can bus, drive profile, Bridge (pure).

What the servo_bridge node, the bench and the tests share: `BusConfig` (which python-can
interface), `DriveConfig` (profile, ids, units, limits, supervision; defaults from the
scenario's robot), `open_drive_bus` -> `Hardware` (bus opened, drives configured). The
profile picks the drives.base.DriveBus from drives.profiles.DRIVES.
"""
from __future__ import annotations

import gc
import ipaddress
from dataclasses import dataclass, field

import can
import numpy as np

from avic_control.plant.motor import DcMotor
from avic_hw_bridge.bridge import Bridge, BridgeConfig, BridgeLoop
from avic_hw_bridge.drives.myrio import DEFAULT_BASE
from avic_hw_bridge.drives.profiles import drive_bus_class
from avic_hw_bridge.udp_can import UdpCanBus
from avic_hw_bridge.units import JointLimits, JointScaling

INTERFACE_LOCAL = ipaddress.ip_network("ff11::/16")
UDP_INTERFACES = ("avic_udp", "udp_multicast")


@dataclass(frozen=True)
class BusConfig:
    interface: str = "virtual"
    channel: str = "avic"
    bitrate: int = 0
    udp_port: int = 43113

    def describe(self) -> str:
        """Which bus, in words: 'emulated CAN bus over UDP multicast group ff11:... port 44045
        (avic_udp, this host only)', 'socketcan can0 (the bit rate set on the link)', 'pcan
        PCAN_USBBUS1 at 1000000 bit/s'."""
        if self.interface == "avic_udp":
            return f"emulated CAN bus over UDP multicast group {self.channel} port {self.udp_port} (avic_udp, this host only)"
        if self.interface == "udp_multicast":
            return (f"CAN over UDP multicast group {self.channel} port {self.udp_port} (python-can udp_multicast, "
                    "this host only)")
        if self.interface == "virtual":
            return f"python-can virtual bus {self.channel!r} (this process only)"
        if self.interface == "socketcan":   # python-can's socketcan takes no bit rate: the link has it
            return f"socketcan {self.channel} (the bit rate set on the link: ip link set {self.channel} type can bitrate N)"
        rate = f"at {self.bitrate} bit/s" if self.bitrate else "at the interface's bit rate"
        return f"{self.interface} {self.channel} {rate}"

    def open(self) -> can.BusABC:
        """The python-can bus. udp_multicast and avic_udp (udp_can.UdpCanBus, the same transport
        with compact frames and no own echoes) are held to an interface-local (ff11::/16) group."""
        kwargs = {}
        if self.interface in UDP_INTERFACES:
            try:
                group = ipaddress.ip_address(self.channel)
            except ValueError:
                raise ValueError(f"{self.interface} channel must be an IPv6 group, got {self.channel!r}") from None
            if group not in INTERFACE_LOCAL:
                raise ValueError(f"{self.interface}: use an interface-local group (ff11::/16) so frames never "
                                 f"leave the host, got {self.channel}")
            if self.interface == "avic_udp":
                return UdpCanBus(self.channel, port=self.udp_port)
            kwargs["port"] = self.udp_port
        elif self.bitrate and self.interface not in ("virtual",):
            kwargs["bitrate"] = self.bitrate
        return can.Bus(interface=self.interface, channel=self.channel, **kwargs)


@dataclass(frozen=True)
class DriveConfig:
    profile: str
    scalings: list
    limits: list
    period_ns: int                       # the control period (integer ns)
    node_ids: list = field(default_factory=list)
    master_node_id: int = 127
    myrio_base_id: int = DEFAULT_BASE
    command_timeout_s: float = 0.05
    enable_timeout_s: float = 2.0
    heartbeat_ms: int = 50
    heartbeat_timeout_s: float = 0.25
    following_error_rad: float = 0.1
    tpdo2_every: int = 4
    torque_constant_nm_a: float = DcMotor.torque_constant_nm_a

    @classmethod
    def from_scenario(cls, scenario, *, profile="epos4", node_ids=None, counts_per_rev=4096, gear_ratio=None,
                      directions=None, offsets_rad=None, velocity_unit="rpm", rated_torque_mNm=93.4,
                      qd_max_rad_s=3.0, **kw) -> "DriveConfig":
        robot = scenario.robot
        n = len(robot["arm"]["lengths_m"])
        motor = DcMotor.from_config(robot["motor"])
        gear = motor.gear_ratio if gear_ratio is None else float(gear_ratio)
        directions = directions or [1] * n
        offsets = offsets_rad or [0.0] * n
        scalings = [JointScaling(counts_per_rev, gear, int(directions[i]), float(offsets[i]), velocity_unit,
                                 rated_torque_mNm, motor.gear_efficiency) for i in range(n)]
        bounds = np.asarray(robot["arm"].get("joint_limits_rad", [[-np.pi, np.pi]] * n), dtype=float)
        limits = [JointLimits(float(lo), float(hi), float(qd_max_rad_s)) for lo, hi in bounds]
        return cls(profile=profile, scalings=scalings, limits=limits, period_ns=scenario.period_ns,
                   node_ids=list(node_ids or range(1, n + 1)),
                   torque_constant_nm_a=motor.torque_constant_nm_a, **kw)


class Hardware:
    """An opened bus with configured drives; `make_loop` gives the BridgeLoop over them."""

    def __init__(self, cfg: DriveConfig, can_bus: can.BusABC):
        """Open the drive bus on a collected and frozen heap. A full collection scans every
        object of the process under the GIL, long enough to trip the command watchdog if it comes
        due in the loop, and to make the heartbeats it holds back look stale to the first cycle if
        run when the loop starts (bench/RESULTS.md, "A full garbage collection beside the loop").
        So it is done here, before the bus listens, where a pause costs nothing, and the heap is
        frozen (gc.freeze) until close(): later collections see only what the loop allocates."""
        gc.collect()
        gc.freeze()
        self.cfg = cfg
        self.bus = drive_bus_class(cfg.profile).open(cfg, can_bus)

    def configure(self) -> "Hardware":
        try:
            self.bus.configure()
        except BaseException:
            self.close()
            raise
        return self

    def make_loop(self, **kw) -> BridgeLoop:
        c = self.cfg
        bridge = Bridge(BridgeConfig(c.limits, c.period_ns, c.command_timeout_s, c.enable_timeout_s,
                                     following_error_rad=c.following_error_rad))
        return BridgeLoop(bridge, self.bus, **kw)

    @staticmethod
    def timing(loop: BridgeLoop, last: int | None = 1000) -> dict:
        """Overruns and p50/p99 (ms, nearest rank) of the loop's timings (bridge.LoopStats), over
        its last `last` cycles (None: all it keeps). By partition: servo_bridge's status report
        computes it on the cycle's thread every second (np.percentile of the four lists took
        0.43 ms, a cycle's slack)."""
        s = loop.stats
        out = {"overruns": s.overruns}
        for name in ("cycle", "feedback", "command", "period"):
            values = getattr(s, name)
            values = values[-last:] if last else values
            if values:
                a = np.fromiter(values, float, len(values))
                ranks = ((a.size - 1) // 2, round(0.99 * (a.size - 1)))
                a.partition(ranks)
                out[f"{name}_ms_p50"], out[f"{name}_ms_p99"] = (round(float(a[r]) * 1e3, 3) for r in ranks)
        return out

    def close(self) -> None:
        try:
            self.bus.close()
        finally:
            self.bus.shutdown()
            gc.unfreeze()


def open_drive_bus(bus_cfg: BusConfig, drive_cfg: DriveConfig) -> Hardware:
    return Hardware(drive_cfg, bus_cfg.open()).configure()
