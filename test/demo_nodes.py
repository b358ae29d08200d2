"""Two tiny nodes on the shared runtime, for test_ros_runtime.py.

    python test/demo_nodes.py talker   [--ros-args -p rate_hz:=50.0 -p mode:=count]
    python test/demo_nodes.py listener [--ros-args -p max_messages:=3]
    python test/demo_nodes.py chain    --node talker [--ros-args ...] --node listener [--ros-args ...]

talker publishes std_msgs/String "<mode> <n>" on `chatter` at `rate_hz` (a timer); its
parameters exercise the range, choices and on_change paths of `declare_parameters`. With
`burst` > 0 it publishes that many messages 1 ms apart instead (after printing `BURST`) and
stops: its run then ends as a graph node's does when its last step is out.
listener has no timer (only a subscription, so EventsExecutor has nothing to wake it); it
prints one line `RECEIVED <data>` per message on stdout, and stops on its own (exit 0) after
`max_messages` messages when that is > 0, and raises RuntimeError on message `raise_at` (> 0).
`chain` runs both in one process (composition.run_composed, each with its own command line, as
control_chain does). The listener's release() (teardown.Releasing) takes `stuck_in_release_s`;
its destroy_node prints `DESTROYING cpus=<n>` (how run() schedules the DDS tear-down) and then
holds the GIL for `gil_held_in_destroy_s` (a tear-down stuck in native code).
DEMO_CLEANUP_TIMEOUT_S and DEMO_DDS_TEARDOWN_S shorten run()'s two bounds.
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
import time

from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from avic_ros import teardown
from avic_ros.composition import node_options, run_composed
from avic_ros.runtime import CLEANUP_TIMEOUT_S, ParamSpec, declare_parameters, run, wait_for_subscribers

TALKER_PARAMS = (
    ParamSpec("rate_hz", float, 20.0, "publish rate (Hz)", range=(0.1, 1000.0)),
    ParamSpec("mode", str, "count", "message prefix", choices=("count", "hello")),
    ParamSpec("wait_for_subscribers", int, 0, "block at start until this many subscribers (0: no wait)",
              range=(0, 10)),
    ParamSpec("burst", int, 0, "publish this many messages 1 ms apart, then stop (0: the timer)", range=(0, 100000)),
    ParamSpec("depth", int, 10, "publisher history depth (reliable, keep last)", range=(1, 100000)),
)
LISTENER_PARAMS = (
    ParamSpec("max_messages", int, 0, "stop after this many messages (0: never)", range=(0, 1_000_000)),
    ParamSpec("stuck_in_release_s", float, 0.0, "release takes this long (a stuck release)", range=(0.0, 600.0)),
    ParamSpec("gil_held_in_destroy_s", float, 0.0, "destroy_node holds the GIL this long (a stuck DDS tear-down)",
              range=(0.0, 600.0)),
    ParamSpec("depth", int, 10, "subscription history depth (reliable, keep last)", range=(1, 100000)),
    ParamSpec("raise_at", int, 0, "raise RuntimeError on this message (0: never)", range=(0, 1_000_000)),
)


class Talker(Node):
    def __init__(self) -> None:
        super().__init__("talker", **node_options())
        self.params = declare_parameters(self, TALKER_PARAMS, on_change=self._on_change)
        self.publisher = self.create_publisher(String, "chatter", self.params["depth"])
        self.count = 0
        self.finished = Future()
        wanted = self.params["wait_for_subscribers"]
        if wanted and not wait_for_subscribers(self, self.publisher, wanted, timeout_s=10.0):
            raise RuntimeError(f"no {wanted} subscriber(s) on chatter after 10 s")
        if self.params["burst"]:
            self.timer = self.create_timer(0.5, self._burst)   # the subscriber's side of the match settles
        else:
            self.timer = self.create_timer(1.0 / self.params["rate_hz"], self._tick)
        print("READY talker", flush=True)

    def _on_change(self, changed: dict) -> str | None:
        if "rate_hz" in changed:
            self.timer.timer_period_ns = int(1e9 / changed["rate_hz"])
        return None

    def _tick(self) -> None:
        self.count += 1
        self.publisher.publish(String(data=f"{self.params['mode']} {self.count}"))

    def _burst(self) -> None:
        self.timer.cancel()
        if self.finished.done():
            return
        print("BURST", flush=True)
        for _ in range(self.params["burst"]):
            self._tick()
            time.sleep(0.001)
        self.finished.set_result(0)


class Listener(Node):
    def __init__(self) -> None:
        super().__init__("listener", **node_options())
        self.params = declare_parameters(self, LISTENER_PARAMS)
        self.finished = Future()
        self.received = 0
        self.create_subscription(String, "chatter", self._on_message, self.params["depth"])
        print("READY listener", flush=True)

    def release(self) -> None:
        time.sleep(self.params["stuck_in_release_s"])

    def destroy_node(self) -> None:
        print(f"DESTROYING cpus={len(os.sched_getaffinity(0))}", flush=True)
        held = self.params["gil_held_in_destroy_s"]
        if held:
            ctypes.PyDLL(None).sleep(math.ceil(held))   # libc's sleep, called with the GIL held
        super().destroy_node()

    def _on_message(self, msg: String) -> None:
        self.received += 1
        if self.received == self.params["raise_at"]:
            raise RuntimeError(f"raise_at {self.received}")
        print(f"RECEIVED {msg.data}", flush=True)
        limit = self.params["max_messages"]
        if limit and self.received >= limit and not self.finished.done():
            self.finished.set_result(0)


NODES = {"talker": Talker, "listener": Listener}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) > 1 and argv[1] == "chain":
        groups = [[]]
        for arg in argv[2:]:
            groups.append([]) if arg == "--node" else groups[-1].append(arg)
        return run_composed([(g[0], NODES[g[0]], g[1:]) for g in groups[1:]], prog="demo_chain")
    if len(argv) < 2 or argv[1] not in NODES:
        sys.stderr.write(f"usage: {argv[0]} {{{'|'.join(NODES)}|chain}} [--ros-args ...]\n")
        return 2
    cleanup = float(os.environ.get("DEMO_CLEANUP_TIMEOUT_S", CLEANUP_TIMEOUT_S))
    teardown.DDS_TEARDOWN_S = float(os.environ.get("DEMO_DDS_TEARDOWN_S", teardown.DDS_TEARDOWN_S))
    return run(NODES[argv[1]], [argv[0], *argv[2:]], prog=f"demo_{argv[1]}", cleanup_timeout_s=cleanup)


if __name__ == "__main__":
    sys.exit(main())
