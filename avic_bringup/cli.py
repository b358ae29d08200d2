"""The avic command: avic_sim.cli's subcommands plus `avic hw` (avic_hw_bridge.commissioning)."""
from __future__ import annotations

import sys

from avic_hw_bridge.commissioning.cli import add_hw_parser
from avic_sim import cli


def main(argv=None) -> int:
    """`avic`: its exit code (each subcommand's help says which)."""
    return cli.main(argv, extensions=(add_hw_parser,))


if __name__ == "__main__":
    sys.exit(main())
