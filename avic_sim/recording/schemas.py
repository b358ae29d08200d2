"""ROS 2 message types as a recording stores them, without rclpy: the `ros2msg` schema text of
a type (the concatenated .msg text rosbag2 stores), a channel's `offered_qos_profiles` YAML
(rosbag2's), and mcap_ros2's CDR encoder and decoder built from the schema text."""
from __future__ import annotations

import functools
import importlib.util
import os
import re
import sys
from pathlib import Path

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic


_PRIMITIVES = frozenset(("bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"))
_SEPARATOR = "=" * 80


def _split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'Type')."""
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a ROS 2 message type name: {type_name!r} (expected pkg/msg/Type)")


def _share_candidates(pkg: str) -> list[Path]:
    """<prefix>/share/<pkg> of the prefix that holds the python package `pkg`, then the
    AMENT_PREFIX_PATH prefixes, then sys.prefix (a venv with the PyPI ROS wheels)."""
    out = []
    try:
        spec = importlib.util.find_spec(pkg)  # locates the package without importing it
    except (ImportError, ValueError):
        spec = None
    locations = list(spec.submodule_search_locations or []) if spec else []
    for loc in locations:
        for parent in Path(loc).resolve().parents:
            out.append(parent / "share" / pkg)
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        out.append(Path(prefix) / "share" / pkg)
    out.append(Path(sys.prefix) / "share" / pkg)
    return out


@functools.lru_cache(maxsize=None)
def _msg_text(pkg: str, name: str) -> str:
    for share in _share_candidates(pkg):
        path = share / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise FileNotFoundError(f"no message definition {pkg}/msg/{name}.msg (looked in "
                            f"{', '.join(str(p / 'msg') for p in _share_candidates(pkg))})")


def _dependencies(text: str, pkg: str) -> set[str]:
    """Complex field types of a .msg text as 'pkg/Type' (unqualified: same package;
    `Header`: std_msgs/Header)."""
    deps = set()
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = re.sub(r"\[[^\]]*\]$", "", line.split()[0]).split("<=")[0]
        if field_type in _PRIMITIVES:
            continue
        if "/" in field_type:
            dep_pkg, dep_name = _split_type(field_type)
        elif field_type == "Header":
            dep_pkg, dep_name = "std_msgs", "Header"
        else:
            dep_pkg, dep_name = pkg, field_type
        deps.add(f"{dep_pkg}/{dep_name}")
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The full `ros2msg` schema text of a type, as rosbag2 writes it: the type's .msg text,
    then for each dependency (depth first, each once, in sorted order) a line of 80 '=',
    `MSG: pkg/Type` and its text."""
    seen: set[str] = set()

    def text_of(pkg: str, name: str) -> str:
        text = _msg_text(pkg, name)
        for dep in sorted(_dependencies(text, pkg)):
            if dep not in seen:
                seen.add(dep)
                text += f"\n{_SEPARATOR}\nMSG: {dep}\n" + text_of(*_split_type(dep))
        return text

    return text_of(*_split_type(type_name))


def qos_yaml(reliability: str = "reliable", durability: str = "volatile", history: str = "keep_last",
             depth: int = 1000, publishers: int = 1) -> str:
    """`offered_qos_profiles` as rosbag2 (metadata version 9, Jazzy) writes it: one entry per
    publisher, policy names as strings, infinite deadline/lifespan/lease. The default depth is
    the nodes' (avic_ros.messages.PUBLISH_DEPTH)."""
    inf = "\n    sec: 9223372036\n    nsec: 854775807"
    entry = (f"- history: {history}\n  depth: {int(depth)}\n  reliability: {reliability}\n"
             f"  durability: {durability}\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: automatic\n"
             f"  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false")
    return "\n".join([entry] * max(int(publishers), 1))


@functools.lru_cache(maxsize=None)
def cdr_encoder(type_name: str):
    """mcap_ros2's CDR encoder for a type (from its ros2msg schema): message -> bytes."""
    return serialize_dynamic(type_name, message_definition(type_name))[type_name]


@functools.lru_cache(maxsize=None)
def cdr_decoder(type_name: str, schema_text: str | None = None):
    """mcap_ros2's CDR decoder for a type: bytes -> message object."""
    return generate_dynamic(type_name, schema_text or message_definition(type_name))[type_name]


_STAMP_TYPES = ("std_msgs/Header", "Header", "std_msgs/msg/Header", "builtin_interfaces/Time",
                "builtin_interfaces/msg/Time")
_CONSTANT = re.compile(r"^\S+\s+\w+\s*=")


def schema_is_stamped(schema_text: str) -> bool:
    """True if the first field of a ros2msg schema is a Header or a Time: its CDR then starts
    with the stamp (int32 sec, uint32 nanosec at bytes 4..12)."""
    for line in schema_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("MSG:") or line.startswith("="):
            return False
        if _CONSTANT.match(line) or len(line.split()) < 2:
            continue  # a constant (TYPE NAME=VALUE) is not a field
        return line.split()[0] in _STAMP_TYPES
    return False


@functools.lru_cache(maxsize=None)
def is_stamped(type_name: str) -> bool:
    """schema_is_stamped of a type's ros2msg schema (message_definition): its CDR carries the stamp
    right after the encapsulation header (avic_ros.topics.stamp_ns)."""
    return schema_is_stamped(message_definition(type_name))
