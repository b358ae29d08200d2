"""The drive emulators by drive profile (the drive_emulator executable's `--profile`), and their
fault injection (pure, no ROS).

A new emulated drive is one module with a class like emulated.epos4.Epos4Emulator (`profile`,
`build`, `start`, `close`, `inject`, `arm`) and one entry in EMULATORS.

Fault injection (`inject(kind, joint, **kw)` of every emulator), for tests and for the
drive_emulator executable's `--inject`:
  emcy              the drive faults with an EMCY (code, register)
  heartbeat_loss    the drive goes silent: no heartbeat, no PDO, no SDO answer (myRIO: no feedback)
  bus_error         `count` CAN error frames on the bus
  truncated         the next `count` feedback frames of the drive are cut short
  corrupt           the next feedback frame carries random bytes (right length; myRIO: bad CRC)
  following_error   the drive's position loop sees an extra `offset_rad` of error (a jammed
                    axis): EPOS4 faults with EMCY 0x8611 after the following-error time-out
  ft_dropout        the F/T sensor is silent for `seconds`
  ft_status         the F/T records carry status word `status`
  ft_garbage        the next `count` F/T datagrams have a wrong size
"""
from __future__ import annotations

import can

from avic_hw_bridge.emulated.arm import EmulatedArm, scalings_from_scenario
from avic_hw_bridge.emulated.epos4 import Epos4Emulator
from avic_hw_bridge.emulated.myrio import MyRioEmulator
from avic_hw_bridge.emulated.netft import FT_FAULTS

EMULATORS = {emulator.profile: emulator for emulator in (Epos4Emulator, MyRioEmulator)}

DRIVE_FAULTS = ("emcy", "heartbeat_loss", "bus_error", "truncated", "corrupt", "following_error")
FAULT_KINDS = DRIVE_FAULTS + FT_FAULTS


def build_emulator(profile: str, bus: can.BusABC, scenario, *, node_ids=None, scalings=None, ft=None,
                   watchdog_s: float = 0.05, timing: str = "lockstep"):
    """The emulator of `profile` for `scenario` on `bus` (not started), feeding `ft` (an
    emulated.netft.NetFtServer) if given. node_ids: EPOS4 only (default 1..n); watchdog_s:
    the myRIO's setpoint watchdog only (wall time); timing: the master's, `free-run` (the
    plant follows the wall clock) or `lockstep` (one period per SYNC): emulated.arm."""
    if profile not in EMULATORS:
        raise ValueError(f"unknown drive profile {profile!r}: {' or '.join(EMULATORS)}")
    if timing not in ("free-run", "lockstep"):
        raise ValueError(f"timing must be free-run or lockstep, got {timing!r}")
    arm = EmulatedArm(scenario, realtime=timing == "free-run")
    return EMULATORS[profile].build(bus, arm, scalings or scalings_from_scenario(scenario), ft,
                                    node_ids=node_ids, watchdog_s=watchdog_s)
