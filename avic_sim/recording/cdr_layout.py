"""Fixed-layout CDR: numpy encode and decode of whole columns of messages whose strings and
sequence lengths are constant (one frame_id, the same joint names), as the batch writer
(avic_sim.recording.batch) encodes a run and the fast scanner (avic_sim.recording.scan)
parses it back. Layout is the byte template; layout_* build the one of each message type."""
from __future__ import annotations

import functools
import struct

import numpy as np


class Layout:
    """Byte layout of a little-endian CDR message whose strings and sequence lengths are fixed:
    a template with the constant bytes and the offsets of the numeric fields. Alignment as
    mcap_ros2 and Fast-CDR: each primitive on its size, counted after the 4-byte header."""

    def __init__(self):
        self.template = bytearray(b"\x00\x01\x00\x00")
        self.fields: list[tuple[str, str, int, int]] = []  # name, dtype, count, offset
        self._const = []

    def _align(self, size: int) -> None:
        pad = (-(len(self.template) - 4)) % size
        self.template += b"\x00" * pad

    def const_u32(self, value: int) -> None:
        self._align(4)
        self._const.append((len(self.template), 4))
        self.template += struct.pack("<I", value)

    def const_string(self, value: str) -> None:
        data = value.encode() + b"\x00"
        self.const_u32(len(data))
        self._const.append((len(self.template), len(data)))
        self.template += data

    def field(self, name: str, dtype: str, count: int = 1) -> None:
        if count == 0:
            return
        size = np.dtype(dtype).itemsize
        self._align(size)
        self.fields.append((name, dtype, count, len(self.template)))
        self.template += b"\x00" * (size * count)

    def header(self, frame_id: str) -> None:
        self.field("sec", "<i4")
        self.field("nanosec", "<u4")
        self.const_string(frame_id)

    def f64_sequence(self, name: str, n: int) -> None:
        self.const_u32(n)
        self.field(name, "<f8", n)

    @functools.cached_property
    def dtype(self) -> np.dtype:
        return np.dtype({"names": [f[0] for f in self.fields],
                         "formats": [(f[1], (f[2],)) if f[2] > 1 or f[0] in _VECTOR_FIELDS else f[1]
                                     for f in self.fields],
                         "offsets": [f[3] for f in self.fields], "itemsize": len(self.template)})

    @functools.cached_property
    def const_ranges(self) -> list[tuple[int, int]]:
        """Merged [start, stop) byte ranges of the constant parts (header, lengths, strings)."""
        out = []
        for start, n in [(0, 4)] + sorted(self._const):
            if out and out[-1][1] == start:
                out[-1] = (out[-1][0], start + n)
            else:
                out.append((start, start + n))
        return out

    def encode(self, n: int, **columns) -> list[bytes]:
        """n messages from column arrays (one row per message) -> list of payloads."""
        size = len(self.template)
        buf = np.empty((n, size), dtype=np.uint8)
        buf[:] = np.frombuffer(bytes(self.template), dtype=np.uint8)
        rec = buf.view(self.dtype).reshape(n)
        for name, value in columns.items():
            rec[name] = value
        raw = buf.tobytes()
        return [raw[i:i + size] for i in range(0, n * size, size)]

    def decode(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, size) uint8 rows -> (structured records, mask of rows whose constant bytes match)."""
        tmpl = np.frombuffer(bytes(self.template), dtype=np.uint8)
        ok = np.ones(len(rows), dtype=bool)
        for a, b in self.const_ranges:
            ok &= np.all(rows[:, a:b] == tmpl[a:b], axis=1)
        return np.ascontiguousarray(rows).view(self.dtype).reshape(len(rows)), ok


_VECTOR_FIELDS = ("position", "velocity", "effort", "v", "w", "p")


def layout_stamped(kind: str, frame_id: str) -> Layout:
    """A geometry_msgs Stamped message: header, then its 6 (wrench: w), 3 (vector3: v) or 7
    (pose: p, position and orientation) float64 fields."""
    lay = Layout()
    lay.header(frame_id)
    lay.field(*{"wrench": ("w", "<f8", 6), "vector3": ("v", "<f8", 3), "pose": ("p", "<f8", 7)}[kind])
    return lay


def layout_joint_state(frame_id: str, names: list[str], n_pos: int, n_vel: int, n_eff: int) -> Layout:
    """sensor_msgs/JointState with these joint names and sequence lengths."""
    lay = Layout()
    lay.header(frame_id)
    lay.const_u32(len(names))
    for name in names:
        lay.const_string(name)
    lay.f64_sequence("position", n_pos)
    lay.f64_sequence("velocity", n_vel)
    lay.f64_sequence("effort", n_eff)
    return lay


def layout_clock() -> Layout:
    """rosgraph_msgs/Clock."""
    lay = Layout()
    lay.field("sec", "<i4")
    lay.field("nanosec", "<u4")
    return lay


def layout_float64() -> Layout:
    """std_msgs/Float64."""
    lay = Layout()
    lay.field("data", "<f8")
    return lay
