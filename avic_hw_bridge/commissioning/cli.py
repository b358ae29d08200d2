"""`avic hw`: the bring-up subcommands, added to the avic command by the bringup level.

Each subcommand module imports python-can and canopen only when it runs, so `avic --help`
and the other subcommands start without them.
"""
from __future__ import annotations

import argparse

from avic_hw_bridge.commissioning import calibrate, check


def add_hw_parser(sub) -> None:
    """Add `avic hw` with its subcommands to the avic command's subparsers `sub`."""
    hw = sub.add_parser("hw", help="bring-up on real drives: check the bus and drives, calibrate the joints",
                        description="Bring-up on real (or emulated) drives, with nothing enabled: "
                        "`check` reads what the drives hold, `calibrate` measures offsets_rad and directions. "
                        "docs/hardware.md is the guide.")
    hwsub = hw.add_subparsers(dest="hw_command", required=True)
    check.add_parser(hwsub)
    calibrate.add_parser(hwsub)
