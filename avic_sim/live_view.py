"""The live view: the graph's topics served to Foxglove over its WebSocket protocol (foxglove-sdk),
each as the CDR the graph carries with the `ros2msg` schema the recorder writes
(avic_sim.recording.schemas.message_definition, the one home of schemas), and the per-topic
decimation by stamp. No ROS import: avic_sim.nodes.live_view subscribes and hands over bytes.

Decimation (`Decimator`): time is cut into slots of 1/rate; a message goes out if it is the
first one of its topic in its slot. In lockstep at 1 kHz and 100 Hz, that is each step stamped
at a multiple of 10 ms, and a resent step (same stamp) never goes out twice. Stamped topics
(a std_msgs/Header or a builtin_interfaces/Time first) are cut on their stamps, the others
(Float64, String) on the time they arrive. A stamp going back (a replay started again) starts
a new slot at once.
"""
from __future__ import annotations

import functools
import ipaddress
import re

import foxglove

from avic_sim.recording.schemas import message_definition

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 100.0


class Decimator:
    """At most one message per slot of period_ns (0: every message)."""

    def __init__(self, rate_hz: float):
        if not rate_hz >= 0:
            raise ValueError(f"rate must be >= 0 Hz, got {rate_hz}")
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._slot = None

    def due(self, ns: int) -> bool:
        """True if a message at ns (stamp or arrival, ns) is the first of its slot."""
        if not self.period_ns:
            return True
        slot = ns // self.period_ns
        if slot == self._slot:
            return False
        self._slot = slot
        return True


class Recent:
    """The last `size` messages of a topic by stamp: the one of a given step, even when another
    topic's message of that step arrives first (the markers of /commanded_pose k take
    /joint_states k and /wrench k, whichever came first)."""

    def __init__(self, size: int = 32):
        self.size = size
        self._by_ns: dict[int, bytes] = {}

    def put(self, ns: int, data: bytes) -> None:
        self._by_ns.pop(ns, None)
        self._by_ns[ns] = data
        if len(self._by_ns) > self.size:
            del self._by_ns[next(iter(self._by_ns))]

    def at(self, ns: int) -> bytes | None:
        """The message stamped ns, else the newest one stamped before ns, else None."""
        data = self._by_ns.get(ns)
        if data is not None:
            return data
        before = [k for k in self._by_ns if k < ns]
        return self._by_ns[max(before)] if before else None


@functools.lru_cache(maxsize=None)
def is_stamped(type_name: str) -> bool:
    """True if the type's first field is a std_msgs/Header or a builtin_interfaces/Time (Clock):
    its CDR carries the stamp right after the encapsulation header (avic_control.topics.stamp_ns)."""
    for line in message_definition(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            return re.split(r"\s+", line)[0] in ("std_msgs/Header", "Header", "builtin_interfaces/Time")
    return False


def is_loopback(host: str) -> bool:
    """True if host is an IP address in 127.0.0.0/8 or ::1 (a name is not: it may resolve anywhere)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_host(host: str) -> str | None:
    """None if host is an IP address to bind to, else the reason (the node's `host` parameter)."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return "must be an IP address (e.g. 127.0.0.1), not a name"
    return None


class LiveServer:
    """A foxglove-sdk WebSocket server (subprotocol foxglove.sdk.v1) on host:port with one channel
    per topic (encoding cdr, schema ros2msg), in a foxglove Context of its own. `log` sends the
    serialized message to the clients subscribed to its topic; with none, it costs a lookup."""

    def __init__(self, topics: dict[str, str], host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 name: str = "avic live_view"):
        self.context = foxglove.Context()
        self.channels = {}
        for topic, type_name in topics.items():
            schema = foxglove.Schema(name=type_name, encoding="ros2msg", data=message_definition(type_name).encode())
            self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr",
                                                    context=self.context)
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self.host = host

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.channels[topic].log(data, log_time=log_time_ns)

    def stop(self) -> None:
        self.server.stop()
