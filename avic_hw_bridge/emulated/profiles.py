"""The drive emulators by drive profile (the drive_emulator executable's `--profile`), and their
fault injection (pure, no ROS).

A new emulated drive is one module with a class like emulated.epos4.Epos4Emulator (`profile`,
`FAULTS`, `build`, `start`, `close`, `inject`, `arm`) and one entry in EMULATORS.

Fault injection (`inject(kind, joint, **kw)` of every emulator), for tests and for the
drive_emulator executable's `--inject`; the keys each kind takes are the emulator's FAULTS and
netft.FT_FAULTS (fault_keys), their values FAULT_VALUES (check_fault):
  emcy              the drive faults with an EMCY (code, register; myRIO: fault_code)
  heartbeat_loss    the drive goes silent: no heartbeat, no PDO, no SDO answer (myRIO: no feedback)
  bus_error         `count` CAN error frames on the bus
  truncated         the next `count` feedback frames of the drive are cut short
  corrupt           the next `count` feedback frames carry random bytes (right length; myRIO: bad CRC)
  following_error   the drive's position loop sees an extra `offset_rad` of error (a jammed
                    axis): EPOS4 faults with EMCY 0x8611 after the following-error time-out
  device_type       EPOS4: 0x1000 reads `value` (another device than a CiA 402 drive)
  identity          EPOS4: 0x1018's vendor-ID reads `value` (another vendor's device)
  error_history     EPOS4: error `code` of the past in the error history 0x1003 (the drive
                    is not faulted now)
  pdo_mapping       EPOS4: the drive has no TPDO2 (0x1801, 0x1A01 do not exist): the bridge's
                    PDO set does not fit
  heartbeat_silent  EPOS4: the drive stops its heartbeat, its 0x1017 unchanged; SDO and PDOs go on
  encoder_offset    EPOS4: the drive's encoder counts from a zero `offset_rad` away (a slipped or
                    re-homed encoder): the master reads the joint offset_rad off
  ft_dropout        the F/T sensor is silent for `seconds`
  ft_status         the F/T records carry status word `status`
  ft_garbage        the next `count` F/T datagrams have a wrong size
"""
from __future__ import annotations

import math
import numbers

import can

from avic_hw_bridge.emulated.arm import EmulatedArm, scalings_from_scenario
from avic_hw_bridge.emulated.epos4 import Epos4Emulator
from avic_hw_bridge.emulated.myrio import MyRioEmulator
from avic_hw_bridge.emulated.netft import FT_FAULTS

EMULATORS = {emulator.profile: emulator for emulator in (Epos4Emulator, MyRioEmulator)}


def _integer(low: int, high: int | None = None):
    return lambda v: (isinstance(v, numbers.Integral) and not isinstance(v, bool) and low <= v
                      and (high is None or v <= high))


def _finite(positive: bool):
    return lambda v: (isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                      and (v > 0 if positive else v != 0))


FAULT_VALUES = {
    "code": ("an EMCY error code 0x0001..0xFFFF", _integer(1, 0xFFFF)),
    "register": ("an error register 0x00..0xFF", _integer(0, 0xFF)),
    "fault_code": ("a myRIO fault code 1..255", _integer(1, 0xFF)),
    "count": ("an integer >= 1", _integer(1)),
    "offset_rad": ("a finite angle in rad, not 0", _finite(positive=False)),
    "seconds": ("a finite number of seconds > 0", _finite(positive=True)),
    "status": ("a status word 0x00000001..0xFFFFFFFF", _integer(1, 0xFFFFFFFF)),
    "value": ("a 32-bit value 0x00000000..0xFFFFFFFF", _integer(0, 0xFFFFFFFF)),
}
"""What each key of a fault may be: (what, check)."""


def fault_keys(profile: str) -> dict[str, tuple[str, ...]]:
    """The faults an emulator of `profile` injects, each with the keys it takes (beside the joint)."""
    return {**EMULATORS[profile].FAULTS, **FT_FAULTS}


def check_fault(profile: str, kind: str, kw: dict) -> None:
    """ValueError saying what is wrong if an emulator of `profile` would not take
    inject(kind, joint, **kw): an unknown kind, a key the kind does not take, a value outside
    FAULT_VALUES."""
    faults = fault_keys(profile)
    if kind not in faults:
        raise ValueError(f"unknown fault {kind!r}: one of {', '.join(faults)}")
    unknown = [key for key in kw if key not in faults[kind]]
    if unknown:
        raise ValueError(f"{kind} ({profile}) takes {', '.join(('joint',) + faults[kind])}, not {', '.join(unknown)}")
    for key, value in kw.items():
        what, ok = FAULT_VALUES[key]
        if not ok(value):
            raise ValueError(f"{key} must be {what}, got {value!r}")


def build_emulator(profile: str, bus: can.BusABC, scenario, *, node_ids=None, scalings=None, ft=None,
                   watchdog_s: float = 0.05, timing: str = "lockstep", heartbeat_ms: int = 0):
    """The emulator of `profile` for `scenario` on `bus` (not started), feeding `ft` (an
    emulated.netft.NetFtServer) if given. node_ids: EPOS4 only (default 1..n); watchdog_s:
    the myRIO's setpoint watchdog only (wall time); timing: the master's, `free-run` (the
    plant follows the wall clock) or `lockstep` (one period per SYNC): emulated.arm;
    heartbeat_ms: EPOS4 only, each drive's heartbeat producer time (0x1017) at power-up (0: off
    until the master sets it)."""
    if profile not in EMULATORS:
        raise ValueError(f"unknown drive profile {profile!r}: {' or '.join(EMULATORS)}")
    if timing not in ("free-run", "lockstep"):
        raise ValueError(f"timing must be free-run or lockstep, got {timing!r}")
    arm = EmulatedArm(scenario, realtime=timing == "free-run")
    return EMULATORS[profile].build(bus, arm, scalings or scalings_from_scenario(scenario), ft,
                                    node_ids=node_ids, watchdog_s=watchdog_s, heartbeat_ms=heartbeat_ms)
