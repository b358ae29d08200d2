"""In-process delivery between composed nodes: what rclcpp's intra-process communication does
and rclpy lacks (composition.run_composed gives each composed node a delivery.BusDelivery on it).

A message that a composed node publishes reaches the composed subscribers of that topic as the
very object published (no serialization, no DDS round trip; subscribers must not modify it; one
published as its CDR, bytes, reaches a typed subscriber decoded), in publish order, from one
pump posted when the bus has a delivery pending and no pump is (one per burst of deliveries,
not one per message; a burst ends at a cycle's answer, the delivery on flush_after, once it has
taken PUMP_SLICE_S): on the spin loop's own thread while it paces cycles, after its turn
(pacer.PACER.soon: a servo_bridge tick's joint state), else a task in the executor's queue
(`Executor.create_task`); either way a subscriber's callback runs after the publisher's
callback returned, never nested inside it. Each subscription holds at most its QoS depth of
undelivered messages; past that the oldest goes and is counted in `dropped` (keep last, as DDS
does; reliable and best effort are alike here, as nothing else can lose a message). A raw
subscription gets the serialized bytes. publish() may be called from any thread (servo_bridge's
cycle thread): the executor's task queue takes posts from any thread, and the deliveries run in
the executor.

The same message still goes out over DDS to the subscribers in other processes (a recorder
of its own, viewers), later: the bus keeps those publications in an outbox and sends them once it has
delivered a message on `flush_after` (the chain's /joint_command: the cycle's command is out),
or, with flush_after None, when a node calls `flush()` (AvicNode.hold_deferred, send_deferred:
servo_bridge in free-run, once its next SYNC is out, in the wait for the drives' answer), and
whenever the outbox reaches `outbox_limit`; so an observer never delays the loop. A publisher
with no subscriber in another process skips DDS altogether. Whether one has is counted again
every RECOUNT_S (and whenever a node asks for a live count), not at each message: a count is a
call into the rmw, and a step would ask for dozens. A subscriber that joins misses at most
that much of a run, as a late DDS match may. A per-step topic (topics.VIEWER_TOPICS) whose
subscribers in other processes are all best effort, viewers that take what they get, goes out
at topics.VIEWER_HZ by its stamps (the first message of each slot, timebase.Decimator; an
unstamped one by the clock), not every step; once a reliable subscriber is among them (a
recorder of its own, `ros2 topic echo`), every message does again, from the recount that
finds it.

The tap (`attach_tap`, a `Tap`): one observer in the process itself, the chain's recording
(avic_sim.nodes.recorder composed in control_chain), sees every message published on its
`topics` as the object published, its topic and the wall-clock time of the publish (ns), on the
publisher's thread, before any delivery; it must not block. It counts as one subscriber of each
of its topics (subscriber_count), as a recorder in another process would. Its `pump()` runs at
the end of each flush, on the flushing thread: the observers' slot, where the recording writes.

Work for observers only (the controller's desired wrench, force error, psi and mode, the IK's
manipulability: built and published by AvicNode.after_answer) waits in `later` until the chain's
answer, the first delivery on `answer_topic` (/joint_command), is done, and runs before that
answer's flush; a burst with no answer runs it once nothing is left to deliver. So it costs the
period, not the loop (bench/RESULTS.md, "Costs per message in a composed chain").

A composed subscription whose topic has a composed publisher takes no DDS copy: rclpy has
neither ignore_local_publications nor the publisher's GID to tell the copies apart, so `seal()`
(all nodes built, before the first spin) hands back those DDS subscriptions for removal; such
a subscriber then hears no publisher of another process on that topic. Subscriptions to any
other topic stay on DDS. A callback that raises stops the deliveries: `failure` completes
with (node name, exception) and the container ends the run.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from rclpy.qos import QoSReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.task import Future

from avic_control.timebase import Decimator
from avic_ros.messages import cdr
from avic_ros.pacer import PACER
from avic_ros.topics import VIEWER_HZ, VIEWER_TOPICS, stamp_ns

OUTBOX_LIMIT = 10_000  # publications held for DDS at most; a full outbox is sent at once
RECOUNT_S = 0.05       # the DDS subscriber counts the bus decides by are at most this old
PUMP_SLICE_S = 0.01    # a pump's time at most before it posts the next at a cycle's answer (_pump)


class Tap(Protocol):
    """What sees every message the composed nodes publish on its topics (module doc)."""

    topics: frozenset[str]
    """The topics it takes; it counts as one subscriber of each."""

    def offer(self, topic: str, msg, time_ns: int) -> None:
        """msg (the published object, not to be modified) was published on topic at time_ns (wall
        clock, ns); called on the publisher's thread: it must not block."""

    def pump(self) -> None:
        """The observers' slot (flush): the tap's queued work, on the calling thread, briefly."""


class LocalSubscription:
    """One composed subscription: its queue, its callback, and the DDS subscription it replaces."""

    def __init__(self, bus: "IntraProcessBus", node, topic: str, callback: Callable[[Any], None],
                 depth: int, raw: bool, dds_subscription):
        self.bus, self.node, self.topic_name = bus, node, topic
        self.callback, self.raw, self.dds = callback, raw, dds_subscription
        self.queue: deque = deque()
        self.depth = max(int(depth), 1)
        self.dropped = 0
        self.active = False      # set by seal(): the topic has a composed publisher

    def get_publisher_count(self) -> int:
        """Composed publishers of the topic, plus those DDS sees while the DDS subscription lives."""
        local = len(self.bus.publishers.get(self.topic_name, ()))
        return local if self.active else local + self.dds.get_publisher_count()

    def __getattr__(self, name):
        return getattr(self.dds, name)

    def _offer(self, msg) -> None:
        if len(self.queue) >= self.depth:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(msg)
        self.bus._pending(self)

    def _deliver(self) -> None:
        """The oldest queued message to the callback (none left: the turn of a dropped one)."""
        if not self.queue:
            return
        msg = self.queue.popleft()
        try:
            if self.raw:
                msg = cdr(msg)
            elif type(msg) is bytes:
                msg = deserialize_message(msg, self.dds.msg_type)
            self.callback(msg)
        except BaseException as exc:  # noqa: BLE001 - a subscriber's error ends the run, named
            self.bus.failure.set_result((self.node.get_name(), exc))
            return
        if self.topic_name == self.bus.answer_topic:
            self.bus.run_later()
        if self.topic_name == self.bus.flush_after:
            self.bus.flush()


class LocalPublisher:
    """A composed node's publisher: local delivery now, the DDS publication in the outbox."""

    def __init__(self, bus: "IntraProcessBus", node, dds_publisher):
        self.bus, self.node, self.dds = bus, node, dds_publisher
        self.topic_name = dds_publisher.topic_name
        self.remote = 0          # DDS subscribers (other processes), as last counted
        self.every_step = True   # one of them is reliable, or the topic is not thinned for viewers
        self.thinned = Decimator(VIEWER_HZ) if self.topic_name in VIEWER_TOPICS else None
        self.stamped = hasattr(dds_publisher.msg_type, "header")
        self._unsure = False     # the graph showed fewer subscribers than are matched: ask again

    def count(self) -> None:
        """Count the DDS subscribers again; if that changed, ask the graph whether one of them is
        reliable (every step, too, while it shows fewer than are matched)."""
        remote = self.dds.get_subscription_count()
        if self.thinned is not None and (remote != self.remote or self._unsure):
            local = self.bus.node_names()
            seen = [info.qos_profile.reliability for info in self.node.get_subscriptions_info_by_topic(self.topic_name)
                    if info.node_name not in local]
            self._unsure = len(seen) < remote
            self.every_step = self._unsure or QoSReliabilityPolicy.RELIABLE in seen
        self.remote = remote

    def for_viewers(self, msg) -> bool:
        """Whether msg is the one of its VIEWER_HZ slot (by its header stamp, or the clock)."""
        if self.stamped:
            if type(msg) is bytes:
                return self.thinned.due(stamp_ns(msg))
            stamp = msg.header.stamp
            return self.thinned.due(stamp.sec * 1_000_000_000 + stamp.nanosec)
        return self.thinned.due(time.monotonic_ns())

    def publish(self, msg) -> None:
        self.bus.publish(self, msg)

    def get_subscription_count(self) -> int:
        """DDS subscribers (other processes once sealed), and the composed ones (the tap too)."""
        self.count()
        return self.remote + self.bus.subscriber_count(self.topic_name)

    def __getattr__(self, name):
        return getattr(self.dds, name)


class IntraProcessBus:
    """The composed nodes' topics in one process; see the module doc."""

    def __init__(self, executor, flush_after: str | None = "/joint_command", outbox_limit: int = OUTBOX_LIMIT):
        self.executor = executor
        self.flush_after = flush_after
        self.answer_topic = flush_after      # the chain's answer: `later` runs once it is delivered
        self.outbox_limit = outbox_limit
        self.tap: Tap | None = None      # attach_tap
        self.publishers: dict[str, list[LocalPublisher]] = {}
        self.subscriptions: dict[str, list[LocalSubscription]] = {}
        self.outbox: deque = deque()
        self.failure = Future()
        self.stop_requested: Callable[[], bool] = lambda: False   # the container's: a SIGINT, SIGTERM came
        self.pump_slice_s = PUMP_SLICE_S
        self._recount_at = 0.0           # monotonic time of the next recount
        self._turns: deque = deque()     # one entry per offered message, in publish order
        self._later: deque = deque()     # (node, work) for observers, in order (defer)
        self._pumping = False            # a pump task is posted or running
        self._lock = threading.Lock()
        self._flushing = threading.Lock()   # flush() from a node's cycle thread and from the executor

    def publisher(self, node, dds_publisher) -> LocalPublisher:
        pub = LocalPublisher(self, node, dds_publisher)
        self.publishers.setdefault(pub.topic_name, []).append(pub)
        return pub

    def subscription(self, node, dds_subscription, callback, depth: int, raw: bool = False) -> LocalSubscription:
        sub = LocalSubscription(self, node, dds_subscription.topic_name, callback, depth, raw, dds_subscription)
        self.subscriptions.setdefault(sub.topic_name, []).append(sub)
        return sub

    def seal(self) -> list:
        """Every node is built: a subscription on a topic with a composed publisher goes local.
        Returns (DDS subscription, its node) for each one that local delivery replaces (the caller
        destroys them)."""
        replaced = []
        for topic, subs in self.subscriptions.items():
            if topic in self.publishers:
                for sub in subs:
                    sub.active = True
                    replaced.append((sub.dds, sub.node))
        return replaced

    def attach_tap(self, tap: Tap) -> None:
        """tap sees every message published on its topics from now on (module doc)."""
        self.tap = tap

    def _recount(self) -> None:
        """Count every publisher's DDS subscribers again (RECOUNT_S)."""
        self._recount_at = time.monotonic() + RECOUNT_S
        for pubs in self.publishers.values():
            for pub in pubs:
                pub.count()

    def node_names(self) -> set[str]:
        """The names of the composed nodes that publish or subscribe on the bus."""
        return {pub.node.get_name() for pubs in self.publishers.values() for pub in pubs} | {
            sub.node.get_name() for subs in self.subscriptions.values() for sub in subs}

    def subscriber_count(self, topic: str) -> int:
        """The topic's composed subscribers, and the tap if it takes the topic."""
        return sum(s.active for s in self.subscriptions.get(topic, ())) + (self.tap is not None
                                                                         and topic in self.tap.topics)

    def publish(self, pub: LocalPublisher, msg) -> None:
        tap = self.tap
        if tap is not None and pub.topic_name in tap.topics:
            tap.offer(pub.topic_name, msg, time.time_ns())
        for sub in self.subscriptions.get(pub.topic_name, ()):
            if sub.active:
                sub._offer(msg)
        if time.monotonic() >= self._recount_at:
            self._recount()
        if pub.remote and (pub.every_step or pub.for_viewers(msg)):
            self.outbox.append((pub, msg))
            if len(self.outbox) >= self.outbox_limit:
                self.flush()

    def _pending(self, sub: LocalSubscription) -> None:
        """sub has a new message: its turn goes last; post the pump unless it is posted or running
        (from any thread: the turns and the pump's flag change under one lock)."""
        self._post(self._turns, sub)

    def defer(self, node, work: Callable[[], None]) -> None:
        """Run work() for `node` once the chain's answer is delivered (module doc), in order."""
        self._post(self._later, (node, work))

    def _post(self, queue: deque, item) -> None:
        with self._lock:
            queue.append(item)
            if self._pumping:
                return
            self._pumping = True
        if not PACER.soon(self._pump):   # posted on the spin loop's thread: after its turn
            self.executor.create_task(self._pump)

    def run_later(self) -> None:
        """The deferred work, in order (what it publishes is delivered after it); a raise ends the
        deliveries as a subscriber's does."""
        while self._later and not self.failure.done():
            node, work = self._later.popleft()
            try:
                work()
            except BaseException as exc:  # noqa: BLE001 - ends the run, named
                self.failure.set_result((node.get_name(), exc))

    def _pump(self) -> None:
        """Deliver every turn, those the deliveries add included, in order, then any work still
        deferred (and what it publishes); stop at a failure. Once a cycle's answer is delivered
        (flush_after), what is left goes nowhere once stop_requested(), and to the next pump,
        posted as `_post` does, once this one has run `pump_slice_s`: a lockstep chain, whose
        answer starts the next step, would else run its whole run in one pump, with no turn for
        the executor's timers, and no end on a stop request (an EventsExecutor spin does not end
        at its timeout while events keep coming: rclpy_workarounds.spin_until)."""
        until = time.monotonic() + self.pump_slice_s
        while True:
            with self._lock:
                if self.failure.done() or not (self._turns or self._later):
                    self._pumping = False
                    return
                sub = self._turns.popleft() if self._turns else None
            if sub is None:
                self.run_later()
                continue
            sub._deliver()
            if sub.topic_name == self.flush_after:
                if self.stop_requested():    # the run ends here: no next step's turns
                    with self._lock:
                        self._pumping = False
                    return
                if time.monotonic() >= until:
                    if not PACER.soon(self._pump):
                        self.executor.create_task(self._pump)
                    return

    def flush(self) -> None:
        """Send the outbox over DDS, in publish order (from any thread), then pump the tap."""
        with self._flushing:
            while self.outbox:
                pub, msg = self.outbox.popleft()
                pub.dds.publish(msg)
        if self.tap is not None:
            self.tap.pump()
