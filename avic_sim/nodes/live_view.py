"""live_view: the graph, live in Foxglove. Every topic of the graph (the recorder's), subscribed
raw, is served as it came (CDR, the recorder's ros2msg schemas) over foxglove-sdk's WebSocket
server (avic_sim.live_view.LiveServer) at its step's time (recording.run_clock, as the recorder
logs it), decimated per topic by stamp to `publish_hz`, plus
/markers: the arm, the surface, x_c and the force (avic_control.scene) at each /commanded_pose
that goes out, with that step's /joint_states and /wrench (avic_sim.markers.StepMarkers, which
the recorder uses too).

An observer in its own process, as the recorder is, that never slows the loop: its
subscriptions are best effort, keep last 10, so no publisher of the graph keeps a sample, sends
a repair, or waits at its end for this node's acknowledgement (a reliable reader would get all
three, runtime.DELIVERY_TIMEOUT_S); a viewer that falls behind loses messages, the loop none.
It says on /live_view/ready (latched, true) once each topic of `require` has a matched
publisher; a node that should wait for the viewer before its first step names that topic in its
`wait_ready` (run_sim.sh --live does so for plant_sim), otherwise no node waits for it. It binds
to 127.0.0.1 by default: whoever reaches the address can watch (docs/recording.md). It ends with the run
(/run_end), or on SIGINT/SIGTERM.
"""
from __future__ import annotations

import sys
import time

from rclpy.parameter import Parameter
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from std_msgs.msg import Bool

from avic_control.scene import Scene
from avic_control.timebase import Decimator
from avic_ros.messages import marker_array_cdr, message_class
from avic_ros.node import LATCHED, AvicNode
from avic_ros.runtime import ParameterError, ParamSpec, run
from avic_ros.topics import MARKERS, MARKERS_TYPE, OPTIONAL_TOPICS, PUBLISH_DEPTH, TOPICS, stamp_ns
from avic_sim.live_view import DEFAULT_HOST, DEFAULT_PORT, DEFAULT_RATE_HZ, LiveServer, check_host, is_loopback
from avic_sim.markers import MARKER_TOPICS, StepMarkers
from avic_sim.recording.run_clock import RunClock
from avic_sim.recording.schemas import is_stamped

GRAPH_TOPICS = {**TOPICS, **OPTIONAL_TOPICS}  # what the recorder records (docs/topics.md)
OBSERVER = QoSProfile(depth=PUBLISH_DEPTH, reliability=QoSReliabilityPolicy.BEST_EFFORT,
                      durability=QoSDurabilityPolicy.VOLATILE, history=QoSHistoryPolicy.KEEP_LAST)

SPECS = [
    ParamSpec("host", str, DEFAULT_HOST, "IP address the Foxglove WebSocket server binds to; any but loopback "
              "lets whoever reaches it watch the run", validator=check_host, read_only=True),
    ParamSpec("port", int, DEFAULT_PORT, "TCP port of the server (0: a free one, logged)", range=(0, 65535),
              read_only=True),
    ParamSpec("publish_hz", float, DEFAULT_RATE_HZ, "per topic, at most one message per 1/publish_hz of its "
              "stamps goes out (per-step topics; /diagnostics and /run_end all); 0: every message it gets (a "
              "composed chain sends a best-effort subscriber like this one at most 100 Hz: topics.VIEWER_HZ)",
              range=(0.0, 1e6), read_only=True),
    ParamSpec("require", Parameter.Type.STRING_ARRAY, list(MARKER_TOPICS), "topics of the graph that each need a matched "
              "publisher before /live_view/ready says true", read_only=True),
]


class LiveView(AvicNode):
    NAME = "live_view"
    PARAMS = SPECS

    def __init__(self):
        super().__init__()
        host, rate = self.params["host"], self.params["publish_hz"]
        self.markers = StepMarkers(Scene.from_scenario(self.scenario), rate)
        self.server = LiveServer({**GRAPH_TOPICS, MARKERS: MARKERS_TYPE}, host, self.params["port"])
        self.sent = {t: 0 for t in (*GRAPH_TOPICS, MARKERS)}
        self.clock = RunClock(GRAPH_TOPICS)    # each message at its step's time, as the recorder's
        self.subs = {topic: self.subscription(message_class(type_name), topic, self._callback(topic, rate),
                                              OBSERVER, raw=True)
                     for topic, type_name in GRAPH_TOPICS.items()}
        unknown = [t for t in self.params["require"] if t not in self.subs]
        if unknown:
            raise ParameterError("require", self.params["require"], f"not topics of the graph: {unknown}")
        self.pub_ready = self.publisher(Bool, "/live_view/ready", LATCHED)
        self.ready_timer = self.create_timer(0.02, self.check_ready, clock=self.wall)
        if not is_loopback(host):
            self.get_logger().warn(f"serving on {host}, not loopback: whoever reaches it can watch the run")
        # the URL on stdout too: scripts and tests read the port from it
        print(f"live_view: serving {self.server.url} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
        self.get_logger().info(f"serving {self.server.url}, {len(self.server.channels)} channels, "
                               + (f"{rate:g} Hz per topic" if rate else "every message"))

    def check_ready(self) -> None:
        """/live_view/ready true, once, when every `require` topic has a matched publisher."""
        if self.ready_timer.is_canceled():   # an event queued before its cancel() still calls back
            return
        if all(self.subs[t].get_publisher_count() >= 1 for t in self.params["require"]):
            self.ready_timer.cancel()
            self.pub_ready.publish(Bool(data=True))
            self.get_logger().info(f"matched the publishers of {len(self.params['require'])} topics: ready")

    def _callback(self, topic: str, rate: float):
        decimator = Decimator(rate if topic in TOPICS else 0.0)
        stamped = is_stamped(GRAPH_TOPICS[topic])
        markers = topic in MARKER_TOPICS
        log, clock = self.server.log, self.clock

        def on_message(data: bytes) -> None:
            if decimator.due(stamp_ns(data) if stamped else time.monotonic_ns()):
                log(topic, data, clock.log_time(topic, data))
                self.sent[topic] += 1
            scene = self.markers.offer(topic, data) if markers else None
            if scene is not None:
                log(MARKERS, marker_array_cdr(*scene), scene[0])
                self.sent[MARKERS] += 1

        return on_message

    def on_finish(self) -> None:
        self.get_logger().info(f"sent {sum(self.sent.values())} messages: {self.sent}")

    def release(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


def main(args=None):
    return run(LiveView, args)


if __name__ == "__main__":
    sys.exit(main())
