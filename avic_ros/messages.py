"""Message conversions shared by every avic node (docs/topics.md): numpy <-> ROS messages.

Stamps are integer nanoseconds end to end; `avic_control.timebase.seconds` turns them into the
float time the pure modules take.
"""
from __future__ import annotations

import array
import functools
import importlib
import struct

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3, Vector3Stamped, Wrench, WrenchStamped
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Header, String
from visualization_msgs.msg import Marker

from avic_ros.topics import BASE_FRAME, CDR_HEADER, joint_names

MARKER_TYPES = {"line_strip": Marker.LINE_STRIP, "sphere_list": Marker.SPHERE_LIST, "sphere": Marker.SPHERE,
                "cube": Marker.CUBE, "arrow": Marker.ARROW}
"""avic_control.scene's primitive kinds as visualization_msgs/Marker types."""
LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR,
          "stale": DiagnosticStatus.STALE}


def _split_ns(ns: int) -> tuple[int, int]:
    """ns as a builtin_interfaces/Time's (sec, nanosec)."""
    return divmod(int(ns), 1_000_000_000)


def to_time(ns: int) -> Time:
    stamp = _bare(Time)
    stamp._sec, stamp._nanosec = _split_ns(ns)
    return stamp


def to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def message_class(type_name: str):
    """'pkg/msg/Type' -> the rclpy message class (as rosidl_runtime_py.utilities.get_message)."""
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


# The per-step builders below run ~5 times a control step. They make each message with
# cls.__new__ and set the private slots rosidl_generator_py's constructor would set (the field
# checks off, as that constructor leaves them unless ROS_PYTHON_CHECK_FIELDS=1), a quarter of
# the constructor's time: it takes every field as a keyword, imports the nested types and
# builds each nested message and array twice (bench/RESULTS.md, "Messages without their
# constructor"). test_intra_process checks that each equals the constructor's message and that
# it sets every slot its class has.

def _bare(cls):
    msg = cls.__new__(cls)
    msg._check_fields = False
    return msg


def _header(ns: int, frame: str) -> Header:
    header = _bare(Header)
    header._stamp, header._frame_id = to_time(ns), frame
    return header


def _vector3(x: float, y: float, z: float) -> Vector3:
    v = _bare(Vector3)
    v._x, v._y, v._z = x, y, z
    return v


@functools.lru_cache(maxsize=8)
def _names(n: int) -> tuple[str, ...]:
    return tuple(joint_names(n))


def _floats(values) -> list[float]:
    return np.asarray(values, dtype=float).tolist()


def _doubles(values) -> array.array:
    return array.array("d", _floats(values))


def joint_state(ns: int, q, qd=None, effort=None) -> JointState:
    msg = _bare(JointState)
    msg._header = _header(ns, BASE_FRAME)
    msg._position = _doubles(q)
    msg._name = list(_names(len(msg._position)))
    msg._velocity = array.array("d") if qd is None else _doubles(qd)
    msg._effort = array.array("d") if effort is None else _doubles(effort)
    return msg


def wrench_stamped(ns: int, w, frame: str = BASE_FRAME) -> WrenchStamped:
    fx, fy, fz, tx, ty, tz = _floats(w)
    wrench = _bare(Wrench)
    wrench._force, wrench._torque = _vector3(fx, fy, fz), _vector3(tx, ty, tz)
    msg = _bare(WrenchStamped)
    msg._header, msg._wrench = _header(ns, frame), wrench
    return msg


def wrench_array(msg: WrenchStamped) -> np.ndarray:
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def pose_stamped(ns: int, xy) -> PoseStamped:
    x, y = _floats(xy)[:2]
    position = _bare(Point)
    position._x, position._y, position._z = x, y, 0.0
    orientation = _bare(Quaternion)
    orientation._x, orientation._y, orientation._z, orientation._w = 0.0, 0.0, 0.0, 1.0
    pose = _bare(Pose)
    pose._position, pose._orientation = position, orientation
    msg = _bare(PoseStamped)
    msg._header, msg._pose = _header(ns, BASE_FRAME), pose
    return msg


def vector3_stamped(ns: int, v) -> Vector3Stamped:
    x, y = _floats(v)[:2]
    msg = _bare(Vector3Stamped)
    msg._header, msg._vector = _header(ns, BASE_FRAME), _vector3(x, y, 0.0)
    return msg


def diagnostics(node_name: str, level: str, message: str, values: dict, ns: int) -> DiagnosticArray:
    status = DiagnosticStatus(level=LEVELS[level], name=f"avic/{node_name}", message=message,
                              hardware_id=node_name)
    status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    arr = DiagnosticArray(status=[status])
    arr.header.stamp = to_time(ns)
    return arr


def cdr(msg) -> bytes:
    """The CDR of msg as DDS carries it and a recorder of the graph receives it (plain
    little-endian CDR, each field aligned on its size after the 4-byte header, the padding
    zeroed; it ends with its last field: rclpy.serialization.serialize_message's buffer can
    be longer, e.g. 8 bytes past a JointState whose velocity or effort is empty, which rosbags
    refuses), in a fraction of serialize_message's time for the graph's per-step types: one
    cached struct.Struct per frame_id, joint names and sequence lengths. rclpy's for any other
    type; a message published as its CDR already (bytes: the *_cdr builders) is itself."""
    if type(msg) is bytes:
        return msg
    encode = _ENCODERS.get(type(msg))
    return serialize_message(msg) if encode is None else encode(msg)


def _text(value: str) -> bytes:
    return value.encode() + b"\x00"


def _pad(at: int, size: int) -> str:
    """Pad bytes that align a field of `size` at byte `at` of the body (after the 4-byte header)."""
    return "x" * ((-at) % size)


@functools.lru_cache(maxsize=64)
def _stamped(frame_id: str, n_doubles: int) -> struct.Struct:
    """Header (stamp, frame_id) then n float64s: WrenchStamped, PoseStamped, Vector3Stamped."""
    fid = _text(frame_id)
    at = 12 + len(fid)
    return struct.Struct(f"<4siII{len(fid)}s{_pad(at, 8)}{n_doubles}d")


def _header_values(sec: int, nanosec: int, frame: str) -> tuple:
    """The CDR header and a std_msgs/Header's fields, as _stamped's and _joint_state_layout's
    Structs take them."""
    fid = _text(frame)
    return CDR_HEADER, sec, nanosec, len(fid), fid


def _header_fields(header) -> tuple:
    stamp = header.stamp
    return _header_values(stamp.sec, stamp.nanosec, header.frame_id)


def _pack_stamped(ns: int, frame: str, n: int, values) -> bytes:
    sec, nanosec = _split_ns(ns)
    return _stamped(frame, n).pack(*_header_values(sec, nanosec, frame), *values)


def _wrench_stamped(msg) -> bytes:
    f, t = msg.wrench.force, msg.wrench.torque
    return _stamped(msg.header.frame_id, 6).pack(*_header_fields(msg.header), f.x, f.y, f.z, t.x, t.y, t.z)


def _pose_stamped(msg) -> bytes:
    p, o = msg.pose.position, msg.pose.orientation
    return _stamped(msg.header.frame_id, 7).pack(*_header_fields(msg.header), p.x, p.y, p.z, o.x, o.y, o.z, o.w)


def _vector3_stamped(msg) -> bytes:
    v = msg.vector
    return _stamped(msg.header.frame_id, 3).pack(*_header_fields(msg.header), v.x, v.y, v.z)


@functools.lru_cache(maxsize=64)
def _joint_state_layout(frame_id: str, names: tuple[str, ...], lengths: tuple[int, int, int]) -> tuple:
    """(Struct, its constant middle: the names and the sequence counts interleaved) of a JointState."""
    fid = _text(frame_id)
    fmt, at, const = [f"<4siII{len(fid)}s"], 12 + len(fid), []
    fmt.append(f"{_pad(at, 4)}I")
    at += (-at) % 4 + 4
    const.append(len(names))
    for name in names:
        data = _text(name)
        fmt.append(f"{_pad(at, 4)}I{len(data)}s")
        at += (-at) % 4 + 4 + len(data)
        const += [len(data), data]
    for n in lengths:
        fmt.append(f"{_pad(at, 4)}I")
        at += (-at) % 4 + 4
        if n:   # an empty sequence has no element to align
            fmt.append(f"{_pad(at, 8)}{n}d")
            at += (-at) % 8 + 8 * n
        const.append(n)
    return struct.Struct("".join(fmt)), tuple(const)


def _joint_state(msg) -> bytes:
    position, velocity, effort = msg.position, msg.velocity, msg.effort
    layout, const = _joint_state_layout(msg.header.frame_id, tuple(msg.name),
                                        (len(position), len(velocity), len(effort)))
    n_names = 1 + 2 * len(msg.name)
    return layout.pack(*_header_fields(msg.header), *const[:n_names], const[n_names], *position,
                       const[n_names + 1], *velocity, const[n_names + 2], *effort)


_FLOAT64 = struct.Struct("<4sd")
_CLOCK = struct.Struct("<4siI")


_ENCODERS = {
    WrenchStamped: _wrench_stamped, PoseStamped: _pose_stamped, Vector3Stamped: _vector3_stamped,
    JointState: _joint_state, Float64: lambda m: _FLOAT64.pack(CDR_HEADER, m.data),
    Clock: lambda m: _CLOCK.pack(CDR_HEADER, m.clock.sec, m.clock.nanosec), String: lambda m: string_cdr(m.data),
}


# What only observers read (the controller's desired wrench, force error, psi and mode, the IK's
# manipulability) is published as its CDR, built from the numbers: rclpy's Publisher.publish
# sends bytes as they are, the recording takes them as they are, and a composed subscriber that
# wants the message gets it decoded (intra_process); a third of the time of building the message
# and then its CDR (bench/RESULTS.md, "Observers' messages as their CDR").

def wrench_stamped_cdr(ns: int, w, frame: str = BASE_FRAME) -> bytes:
    """cdr(wrench_stamped(ns, w, frame)), from the numbers."""
    return _pack_stamped(ns, frame, 6, _floats(w))


def vector3_stamped_cdr(ns: int, v) -> bytes:
    """cdr(vector3_stamped(ns, v)): x and y of v, z 0."""
    x, y = _floats(v)[:2]
    return _pack_stamped(ns, BASE_FRAME, 3, (x, y, 0.0))


def float64_cdr(value: float) -> bytes:
    """cdr(Float64(data=value))."""
    return _FLOAT64.pack(CDR_HEADER, float(value))


def string_cdr(text: str) -> bytes:
    """cdr(String(data=text))."""
    data = _text(text)
    return CDR_HEADER + struct.pack("<I", len(data)) + data


def _put(buf: bytearray, align: int, fmt: str, *values) -> None:
    """Append values packed little-endian by fmt to buf (a CDR message from its header on), after
    the pad that aligns them on `align` bytes of the body."""
    buf += struct.pack("<" + _pad(len(buf) - len(CDR_HEADER), align) + fmt, *values)


def _put_text(buf: bytearray, value: str) -> None:
    data = _text(value)
    _put(buf, 4, f"I{len(data)}s", len(data), data)


def _marker_tail() -> bytes:
    """A Marker's fields after its points, all at their defaults (visualization_msgs/Marker,
    Jazzy): no colors, texture_resource "", an empty CompressedImage texture (header 0 "",
    format "", no data), no uv_coordinates, text "", mesh_resource "", an empty MeshFile
    (filename "", no data), mesh_use_embedded_materials false. Each is aligned on 4 bytes at
    most, so from a 4-byte boundary these bytes are the same in every marker."""
    buf = bytearray(CDR_HEADER)
    _put(buf, 4, "I", 0)
    _put_text(buf, "")
    _put(buf, 4, "iI", 0, 0)
    for _ in range(2):
        _put_text(buf, "")
    _put(buf, 4, "II", 0, 0)
    for _ in range(3):
        _put_text(buf, "")
    _put(buf, 4, "I?", 0, False)
    return bytes(buf[len(CDR_HEADER):])


_MARKER_TAIL = _marker_tail()


def marker_array_cdr(ns: int, primitives) -> bytes:
    """avic_control.scene primitives as the CDR of one visualization_msgs/MarkerArray stamped ns
    in BASE_FRAME (what the live view serves and the recording holds on /markers): one Marker
    per primitive (namespace its name, id 0, action ADD, i.e. replace; lifetime 0, forever, not
    frame-locked; orientation identity). A sphere or cube sits at its pose (its one point);
    lines, sphere lists and arrows take their points. Packed from the numbers, a seventh of the
    time of the messages' construction and serialize_message (bench/RESULTS.md, "Markers from
    the numbers"); test_live_view checks it against both."""
    sec, nanosec = _split_ns(ns)
    buf = bytearray(CDR_HEADER)
    _put(buf, 4, "I", len(primitives))
    for prim in primitives:
        _put(buf, 4, "iI", sec, nanosec)
        _put_text(buf, BASE_FRAME)
        _put_text(buf, prim.name)
        _put(buf, 4, "iii", 0, MARKER_TYPES[prim.kind], Marker.ADD)
        single = prim.kind in ("sphere", "cube")
        position = [float(v) for v in prim.points[0]] if single else [0.0, 0.0, 0.0]
        _put(buf, 8, "10d", *position, 0.0, 0.0, 0.0, 1.0, *(float(v) for v in prim.scale))
        _put(buf, 4, "4fiI?", *(float(v) for v in prim.color), 0, 0, False)   # lifetime, frame_locked
        points = [] if single else [float(v) for point in prim.points for v in point]
        _put(buf, 4, "I", len(points) // 3)
        if points:
            _put(buf, 8, f"{len(points)}d", *points)
        _put(buf, 4, "")   # the tail's 4-byte boundary
        buf += _MARKER_TAIL
    return bytes(buf)
