"""The topic contract of the graph (docs/topics.md), imported by the nodes, the recorder, replay
and the batch writer alike: topic names and types, frames, publisher depth, and the time base.
No ROS import: the batch simulator writes the same contract without rclpy.

Stamps are integer nanoseconds end to end (docs/conventions.md, avic_control.timebase).
"""
from __future__ import annotations

import struct

TOPICS: dict[str, str] = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/ft_sensor/raw": "geometry_msgs/msg/WrenchStamped",
    "/wrench": "geometry_msgs/msg/WrenchStamped",
    "/commanded_pose": "geometry_msgs/msg/PoseStamped",
    "/impedance_controller/desired_wrench": "geometry_msgs/msg/WrenchStamped",
    "/impedance_controller/force_error": "geometry_msgs/msg/Vector3Stamped",
    "/impedance_controller/psi": "geometry_msgs/msg/Vector3Stamped",
    "/impedance_controller/mode": "std_msgs/msg/String",
    "/joint_command": "sensor_msgs/msg/JointState",
    "/ik_resolver/manipulability": "std_msgs/msg/Float64",
}
"""Every topic a run records, in the order of one control step, and its type."""
OPTIONAL_TOPICS: dict[str, str] = {"/desired_wrench": "geometry_msgs/msg/WrenchStamped",
                                   "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
                                   "/run_end": "diagnostic_msgs/msg/DiagnosticArray",
                                   "/run_fault": "diagnostic_msgs/msg/DiagnosticArray"}
"""Topics the recorder also records when they are published (the batch has none)."""
MARKERS = "/markers"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
"""The arm, the surface, x_c and the force for a 3D view (avic_control.scene), stamped with the
step of the /commanded_pose they show: what the live viewer serves and the recorder writes, each
building it from the topics above (no node publishes it on the graph)."""
RUN_END = "/run_end"
"""The run's owner (plant_sim, servo_bridge) says here, latched, that the run is over: one
DiagnosticArray status, OK "run complete" or ERROR with why it failed (a latched hardware fault,
a step left unanswered, a graph that did not come up). On a failed end every other node stops
at once (exit 0: the owner is the one that failed) and the recorder closes its file with the
reason, without waiting for a step that will not come."""
RUN_FAULT = "/run_fault"
"""A node that is not the run's owner says here, latched, that it latched a fault the run cannot
go on with (ft_sensor_driver: a sensor status, a dropout longer than fault_after_s): one
DiagnosticArray status, ERROR, the cause. The owner, the one node that ends runs (RUN_END),
fails the run naming that node and cause at once (servo_bridge quick-stops the drives first),
instead of waiting for the step the faulted node no longer answers."""

BASE_FRAME = "base_link"
SENSOR_FRAME = "ft_sensor"
FRAMES: dict[str, str] = {"/ft_sensor/raw": SENSOR_FRAME}
"""frame_id of each stamped topic; BASE_FRAME where not listed."""

def joint_names(n: int) -> list[str]:
    """JointState.name of an n-joint arm: joint1..jointn."""
    return [f"joint{i + 1}" for i in range(n)]


VIEWER_HZ = 100.0
"""The rate of a per-step topic (TOPICS but /clock) for viewers: what live_view serves by
default, and what a composed chain sends over DDS to a process whose subscribers of that topic
are all best effort (a viewer that takes what it gets), by stamp (intra_process); a reliable
subscriber (a recorder of its own, `ros2 topic echo`) gets every step."""
VIEWER_TOPICS = frozenset(TOPICS) - {"/clock"}
"""The topics VIEWER_HZ thins; /clock keeps every tick (a use_sim_time node takes it best effort)."""

PUBLISH_DEPTH = 1000
"""History depth of every publisher of the graph (reliable, keep last). A reliable keep-last
writer overwrites samples a slow reader has not acknowledged yet, so this is how far the
recorder may lag behind the loop without a drop: 1000 messages, 1 s at 1 kHz."""

CDR_HEADER = b"\x00\x01\x00\x00"  # the 4-byte encapsulation header of little-endian plain CDR
CDR_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time right after the 4-byte CDR header


def stamp_ns(data: bytes) -> int:
    """The header stamp (or Clock value) of a little-endian CDR message of a stamped topic, ns."""
    sec, nsec = CDR_STAMP.unpack_from(data, 4)
    return sec * 1_000_000_000 + nsec


_U32 = struct.Struct("<I")


def _aligned(at: int, size: int) -> int:
    """Offset `at` of a CDR message moved up to a multiple of size in its body (after the
    4-byte header)."""
    return at + (4 - at) % size


def _after_header(data: bytes) -> int:
    """Where a stamped message's CDR goes on after its std_msgs/Header (stamp, frame_id)."""
    return 16 + _U32.unpack_from(data, 12)[0]


def stamped_doubles(data: bytes, n: int) -> tuple[float, ...]:
    """The first n float64 fields after the header in a stamped message's CDR: a
    WrenchStamped's force (x, y, z), a PoseStamped's position."""
    return struct.unpack_from(f"<{n}d", data, _aligned(_after_header(data), 8))


def joint_positions(data: bytes) -> tuple[float, ...]:
    """The position of a sensor_msgs/JointState from its CDR (after the header: the names,
    then the position sequence)."""
    at = _aligned(_after_header(data), 4)
    count = _U32.unpack_from(data, at)[0]
    at += 4
    for _ in range(count):
        at = _aligned(at, 4)
        at += 4 + _U32.unpack_from(data, at)[0]
    at = _aligned(at, 4)
    n = _U32.unpack_from(data, at)[0]
    return struct.unpack_from(f"<{n}d", data, _aligned(at + 4, 8) if n else at + 4)
