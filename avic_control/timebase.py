"""The time base of avic: stamps are integer nanoseconds end to end (docs/conventions.md).

`seconds` is the one conversion to the float time the pure modules take, so a node and the batch
compute the same t.
"""
from __future__ import annotations


def seconds(stamp_ns: int) -> float:
    """Time in s from integer nanoseconds."""
    return stamp_ns / 1e9
