"""`avic hw calibrate` (placeholder: the engineer of this subcommand replaces this module)."""
from __future__ import annotations


def add_parser(hwsub) -> None:
    """Add `avic hw calibrate` to the subparsers of `avic hw`."""
    hwsub.add_parser("calibrate", help="not yet")
