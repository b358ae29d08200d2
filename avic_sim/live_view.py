"""The live view: the graph's topics served to Foxglove over its WebSocket protocol (foxglove-sdk),
each as the CDR the graph carries with the `ros2msg` schema the recorder writes
(avic_sim.recording.schemas.message_definition, the one home of schemas), and the per-topic
decimation by stamp. No ROS import: avic_sim.nodes.live_view subscribes and hands over bytes.

Decimation (avic_control.timebase.Decimator) is per topic, on the stamps of stamped topics (a
std_msgs/Header or a builtin_interfaces/Time first: `recording.schemas.is_stamped`), on the arrival time of the
others (Float64, String).
"""
from __future__ import annotations

import ipaddress

import foxglove

from avic_ros.topics import VIEWER_HZ
from avic_sim.recording.schemas import message_definition

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = VIEWER_HZ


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
