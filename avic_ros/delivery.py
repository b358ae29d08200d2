"""How an AvicNode's messages travel: the interface a node is given at construction, and its two
forms. `DDS` for a node in a process of its own; a `BusDelivery` on the container's
intra_process.IntraProcessBus for a composed node (composition.run_composed). The node calls
AvicNode.publisher, subscription and subscribers, which ask its delivery; rclpy's own
create_publisher, create_subscription and count_subscribers stay rclpy's.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Protocol


class Delivery(Protocol):
    """Where a node's publishers and subscriptions are made, and when observers' work runs."""

    local: bool
    """True if composed subscribers get the published objects themselves (no serialization)."""

    def publisher(self, node, msg_type, topic: str, qos_profile, **kw):
        """A publisher of `node` on `topic` (rclpy's create_publisher arguments)."""

    def subscription(self, node, msg_type, topic: str, callback, qos_profile, **kw):
        """A subscription of `node` to `topic` (rclpy's create_subscription arguments, raw= too)."""

    def adopt(self, node, subscription, callback, depth: int):
        """What serves `subscription`, one rclpy made for `node` by itself (its /clock)."""

    def subscribers(self, node, topic: str) -> int:
        """How many subscribers `topic` has, however they are served."""

    def after_answer(self, node, work: Callable[[], None]) -> None:
        """work() once the chain's command for this step is out (at once where nothing waits)."""

    def hold(self) -> None:
        """Publications for other processes wait for send_held() (no-op where nothing is held)."""

    def send_held(self) -> None:
        """After hold(): what waits for other processes goes out now."""


class DdsDelivery:
    """Everything over DDS, as rclpy does it: a node in a process of its own."""

    local = False

    def publisher(self, node, msg_type, topic: str, qos_profile, **kw):
        return node.create_publisher(msg_type, topic, qos_profile, **kw)

    def subscription(self, node, msg_type, topic: str, callback, qos_profile, **kw):
        return node.create_subscription(msg_type, topic, callback, qos_profile, **kw)

    def adopt(self, node, subscription, callback, depth: int):  # noqa: ARG002 - Delivery's signature
        return subscription

    def subscribers(self, node, topic: str) -> int:
        return node.count_subscribers(topic)

    def after_answer(self, node, work: Callable[[], None]) -> None:  # noqa: ARG002 - Delivery's signature
        work()

    def hold(self) -> None:
        pass

    def send_held(self) -> None:
        pass


DDS = DdsDelivery()
"""The delivery of a node in a process of its own."""


class BusDelivery:
    """A composed node's delivery: its topics on the container's IntraProcessBus as well as DDS."""

    local = True

    def __init__(self, bus):
        self.bus = bus

    def publisher(self, node, msg_type, topic: str, qos_profile, **kw):
        return self.bus.publisher(node, node.create_publisher(msg_type, topic, qos_profile, **kw))

    def subscription(self, node, msg_type, topic: str, callback, qos_profile, **kw):
        sub = node.create_subscription(msg_type, topic, callback, qos_profile, **kw)
        depth = qos_profile if isinstance(qos_profile, int) else qos_profile.depth
        return self.bus.subscription(node, sub, callback, depth, raw=kw.get("raw", False))

    def adopt(self, node, subscription, callback, depth: int):
        return self.bus.subscription(node, subscription, callback, depth)

    def subscribers(self, node, topic: str) -> int:
        """DDS's count, plus the composed subscribers the bus serves and its tap (intra_process)."""
        return node.count_subscribers(topic) + self.bus.subscriber_count(node.resolve_topic_name(topic))

    def after_answer(self, node, work: Callable[[], None]) -> None:
        self.bus.defer(node, work)

    def hold(self) -> None:
        self.bus.flush_after = None

    def send_held(self) -> None:
        if self.bus.flush_after is None:
            self.bus.flush()
