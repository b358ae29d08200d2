"""avic_ros.intra_process on its own: order, depth, reliability, raw bytes, a subscriber
that raises, and the DDS copies for another process's subscriber (here: another context, its own
participant), which go out only once the flush topic was delivered. The bus runs here on rclpy's
SingleThreadedExecutor (its task queue is the same contract as EventsExecutor's, which the
composed runs of test_scripts and test_hw_graph use in their own processes): no native executor
in the pytest process."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from std_msgs.msg import Int32, String

from avic_ros.intra_process import IntraProcessBus


@pytest.fixture
def composed(ros_client):
    """Two plain nodes in a context of their own on one executor, with a bus (not sealed)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               signal_handler_options=SignalHandlerOptions.NO)
    nodes = [rclpy.create_node(name, context=context) for name in ("talker", "listener")]
    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    bus = IntraProcessBus(executor, flush_after="/flush")
    try:
        yield bus, nodes, executor
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        context.try_shutdown()


def _seal(bus):
    for dds, node in bus.seal():
        node.destroy_subscription(dds)


def _spin(executor, until, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not until() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    assert until()


def test_messages_arrive_in_order_as_the_published_objects_after_the_publishers_callback(composed):
    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 10))
    got, inside = [], []
    publishing = [False]

    def on_number(m):
        got.append(m)
        inside.append(publishing[0])

    bus.subscription(listener, listener.create_subscription(Int32, "/numbers", on_number, 10), on_number, 10)
    _seal(bus)
    sent = [Int32(data=k) for k in range(5)]

    def burst():
        publishing[0] = True
        for m in sent:
            pub.publish(m)
        publishing[0] = False

    executor.create_task(burst)
    _spin(executor, lambda: len(got) == 5)
    assert [m.data for m in got] == [0, 1, 2, 3, 4] and all(a is b for a, b in zip(got, sent))
    assert inside == [False] * 5              # delivered from the task queue, not nested in publish()
    assert listener.count_subscribers("/numbers") == 0   # its DDS subscription is gone: no DDS copy


def test_one_pump_task_delivers_a_burst_across_topics_in_publish_order_answers_last(composed):
    """Alternating topics keep their publish order across subscriptions; what a callback
    publishes is delivered after the turns already queued; the whole burst, answers included,
    costs one task of the executor's queue, not one per message."""
    bus, (talker, listener), executor = composed
    pubs = {t: bus.publisher(talker, talker.create_publisher(Int32, t, 10)) for t in ("/a", "/b")}
    answer = bus.publisher(listener, listener.create_publisher(Int32, "/answer", 10))
    log = []

    def on(topic):
        def cb(m):
            log.append((topic, m.data))
            if topic == "/a":
                answer.publish(Int32(data=m.data))
        return cb

    for topic in ("/a", "/b", "/answer"):
        cb = on(topic)
        bus.subscription(listener, listener.create_subscription(Int32, topic, cb, 10), cb, 10)
    _seal(bus)
    posted = []
    real = executor.create_task
    executor.create_task = lambda fn, *a, **kw: (posted.append(fn), real(fn, *a, **kw))[1]

    def burst():
        for k in range(3):
            pubs["/a"].publish(Int32(data=k))
            pubs["/b"].publish(Int32(data=10 + k))

    real(burst)
    _spin(executor, lambda: len(log) == 9)
    assert log == [("/a", 0), ("/b", 10), ("/a", 1), ("/b", 11), ("/a", 2), ("/b", 12),
                   ("/answer", 0), ("/answer", 1), ("/answer", 2)]
    assert posted == [bus._pump]


def test_work_deferred_for_observers_runs_after_the_answer_is_delivered_and_before_its_flush(composed):
    """AvicNode.after_answer: the deferred work (and what it publishes) comes after the delivery
    of the answer topic (here the flush topic, as the container's /joint_command) and before
    that answer's flush; in a burst with no answer, once nothing else is left; in order; a raise
    ends the deliveries naming the node."""
    bus, (talker, listener), executor = composed
    step, answer = (bus.publisher(talker, talker.create_publisher(Int32, t, 10)) for t in ("/step", "/flush"))
    observed = bus.publisher(talker, talker.create_publisher(Int32, "/observed", 10))
    log = []
    flush = bus.flush
    bus.flush = lambda: (log.append("flush"), flush())[1]

    def on_step(m):
        log.append(("step", m.data))
        bus.defer(talker, lambda: (log.append(("later", m.data)), observed.publish(Int32(data=m.data))))
        if m.data == 0:
            answer.publish(Int32(data=m.data))

    for topic, cb in (("/step", on_step), ("/flush", lambda m: log.append(("answer", m.data))),
                      ("/observed", lambda m: log.append(("observed", m.data)))):
        bus.subscription(listener, listener.create_subscription(Int32, topic, cb, 10), cb, 10)
    _seal(bus)
    executor.create_task(lambda: step.publish(Int32(data=0)))
    _spin(executor, lambda: ("observed", 0) in log)
    assert log == [("step", 0), ("answer", 0), ("later", 0), "flush", ("observed", 0)]
    del log[:]
    executor.create_task(lambda: step.publish(Int32(data=1)))      # no answer this time
    _spin(executor, lambda: ("observed", 1) in log)
    assert log == [("step", 1), ("later", 1), ("observed", 1)]
    bus.defer(talker, lambda: 1 / 0)
    _spin(executor, bus.failure.done)
    node, exc = bus.failure.result()
    assert node == "talker" and isinstance(exc, ZeroDivisionError)


def test_a_lockstep_chain_gives_the_executor_a_turn_after_each_answer(composed):
    """Seen: Ctrl-C to `run_sim.sh --composed` did not stop the run, and plant_sim's progress line
    came only at 100 %: in lockstep the answer (/flush here, /joint_command there) starts the next
    step, so one pump ran the whole run and the spin loop's stop request and the timers had no
    turn. An answer ends a pump once it has run pump_slice_s (here 0: each answer): a task
    queued meanwhile runs after the step it came in."""
    bus, (talker, listener), executor = composed
    bus.pump_slice_s = 0.0
    step, answer = (bus.publisher(talker, talker.create_publisher(Int32, t, 10)) for t in ("/step", "/flush"))
    steps, seen_at = [], []

    def on_step(m):
        steps.append(m.data)
        if m.data == 2:
            executor.create_task(lambda: seen_at.append(len(steps)))   # e.g. a timer's event
        answer.publish(Int32(data=m.data))

    def on_answer(m):
        if m.data < 200:
            step.publish(Int32(data=m.data + 1))

    for topic, cb in (("/step", on_step), ("/flush", on_answer)):
        bus.subscription(listener, listener.create_subscription(Int32, topic, cb, 10), cb, 10)
    _seal(bus)
    executor.create_task(lambda: step.publish(Int32(data=0)))
    _spin(executor, lambda: len(steps) == 201)
    assert steps == list(range(201))
    assert seen_at and seen_at[0] <= 5, seen_at   # before: not until the run had ended


def test_a_thread_publishing_while_the_executor_delivers_strands_nothing(composed):
    """servo_bridge's cycle thread publishes while the pump runs in the executor: every message
    arrives in order or is counted as dropped by depth, and the last one always arrives (the turns
    and the pump's flag change under one lock)."""
    import threading

    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 10))
    got = []
    cb = lambda m: got.append(m.data)  # noqa: E731
    bus.subscription(listener, listener.create_subscription(Int32, "/numbers", cb, 10), cb, 10)
    _seal(bus)

    def cycle_thread():
        for k in range(2000):
            pub.publish(Int32(data=k))
            if k % 5 == 0:
                time.sleep(0)

    thread = threading.Thread(target=cycle_thread)
    thread.start()
    _spin(executor, lambda: not thread.is_alive() and len(got) >= 2000 - bus.subscriptions["/numbers"][0].dropped)
    thread.join()
    dropped = bus.subscriptions["/numbers"][0].dropped
    assert len(got) == 2000 - dropped and got == sorted(got) and got[-1] == 1999


def test_depth_keeps_the_newest_and_counts_the_rest_reliable_and_best_effort_alike(composed):
    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 10))
    got = {"reliable": [], "best_effort": [], "shallow": []}
    subs = {}
    for key, depth, rel in (("reliable", 100, QoSReliabilityPolicy.RELIABLE),
                            ("best_effort", 100, QoSReliabilityPolicy.BEST_EFFORT),
                            ("shallow", 3, QoSReliabilityPolicy.RELIABLE)):
        qos = QoSProfile(depth=depth, reliability=rel)
        cb = (lambda k: lambda m: got[k].append(m.data))(key)
        subs[key] = bus.subscription(listener, listener.create_subscription(Int32, "/numbers", cb, qos), cb, depth)
    _seal(bus)
    for k in range(50):          # all before any delivery: the queues fill up
        pub.publish(Int32(data=k))
    _spin(executor, lambda: [len(v) for v in got.values()] == [50, 50, 3])
    assert got["reliable"] == got["best_effort"] == list(range(50))
    assert got["shallow"] == [47, 48, 49] and subs["shallow"].dropped == 47 and subs["reliable"].dropped == 0


def test_a_raw_subscription_gets_the_serialized_message(composed):
    from rclpy.serialization import serialize_message

    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(String, "/text", 10))
    got = []
    bus.subscription(listener, listener.create_subscription(String, "/text", got.append, 10, raw=True),
                     got.append, 10, raw=True)
    _seal(bus)
    pub.publish(String(data="hello"))
    _spin(executor, lambda: got)
    assert got == [serialize_message(String(data="hello"))]


def test_a_subscriber_that_raises_stops_the_deliveries_and_is_named(composed):
    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 10))
    got = []

    def fragile(m):
        if m.data == 2:
            raise RuntimeError("no twos")
        got.append(m.data)

    bus.subscription(listener, listener.create_subscription(Int32, "/numbers", fragile, 10), fragile, 10)
    _seal(bus)
    for k in range(5):
        pub.publish(Int32(data=k))    # never raises: the subscriber runs later
    _spin(executor, bus.failure.done)
    node, exc = bus.failure.result()
    assert node == "listener" and isinstance(exc, RuntimeError) and str(exc) == "no twos"
    executor.spin_once(timeout_sec=0.1)
    assert got == [0, 1]


def test_another_processs_subscriber_gets_the_dds_copy_once_the_flush_topic_is_delivered(composed, ros_client):
    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 100))
    flush = bus.publisher(talker, talker.create_publisher(Int32, "/flush", 10))
    local = []
    bus.subscription(listener, listener.create_subscription(Int32, "/flush", local.append, 10), local.append, 10)
    remote = []
    ros_client.node.create_subscription(Int32, "/numbers", lambda m: remote.append(m.data), 100)
    _seal(bus)
    _spin(executor, lambda: pub.get_subscription_count() == 1)       # the remote one only
    assert pub.get_subscription_count() == 1 and flush.get_subscription_count() == 1   # local listener
    for k in range(10):
        pub.publish(Int32(data=k))
    assert len(bus.outbox) == 10            # held: nothing delivered on /flush yet
    for _ in range(5):
        ros_client.executor.spin_once(timeout_sec=0.05)
    assert remote == []
    flush.publish(Int32(data=0))             # no remote subscriber: not in the outbox
    _spin(executor, lambda: local)
    assert not bus.outbox
    deadline = time.monotonic() + 5
    while len(remote) < 10 and time.monotonic() < deadline:
        ros_client.executor.spin_once(timeout_sec=0.05)
    assert remote == list(range(10))


def test_the_bus_counts_dds_subscribers_every_recount_s_and_a_late_one_gets_the_copies_after(composed, ros_client):
    """Not one rmw count a message: at most one a publisher every RECOUNT_S (plus one per live
    count a node asks for). A subscriber in another process that matches mid-run gets the copies
    once a recount has seen it, with nobody asking for a count."""
    from avic_ros.intra_process import RECOUNT_S

    bus, (talker, listener), executor = composed
    bus.flush_after = None
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 100))
    count = pub.dds.get_subscription_count
    calls = []
    pub.dds.get_subscription_count = lambda: (calls.append(1), count())[1]
    _seal(bus)
    t0 = time.monotonic()
    for k in range(500):
        pub.publish(Int32(data=k))
    elapsed = time.monotonic() - t0
    assert not bus.outbox and 1 <= len(calls) <= 1 + elapsed / RECOUNT_S
    remote = []
    ros_client.node.create_subscription(Int32, "/numbers", lambda m: remote.append(m.data), 100)
    _spin(executor, lambda: count() == 1)      # matched; the bus has not counted it yet
    k, deadline = 1000, time.monotonic() + 5
    while not remote and time.monotonic() < deadline:
        pub.publish(Int32(data=k))
        bus.flush()
        k += 1
        ros_client.executor.spin_once(timeout_sec=0.002)
    assert remote and 1000 <= remote[0] and remote == list(range(remote[0], remote[0] + len(remote)))


def test_with_no_flush_topic_the_dds_copies_wait_for_flush_from_a_cycle_thread_in_order(composed, ros_client):
    """flush_after None (servo_bridge's chain): delivering any topic sends nothing over DDS; the
    owner's flush() does, from its cycle thread (BridgeLoop.on_sent), in publish order."""
    import threading

    bus, (talker, listener), executor = composed
    bus.flush_after = None
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 100))
    local = []
    bus.subscription(listener, listener.create_subscription(Int32, "/numbers", local.append, 100), local.append, 100)
    remote = []
    ros_client.node.create_subscription(Int32, "/numbers", lambda m: remote.append(m.data), 100)
    _seal(bus)
    _spin(executor, lambda: pub.get_subscription_count() == 2)     # the remote one and the local one
    for k in range(20):
        pub.publish(Int32(data=k))
    _spin(executor, lambda: len(local) == 20)
    for _ in range(5):
        ros_client.executor.spin_once(timeout_sec=0.05)
    assert len(bus.outbox) == 20 and remote == []                 # delivered locally, held for DDS
    flusher = threading.Thread(target=bus.flush)
    flusher.start()
    flusher.join(5)
    assert not bus.outbox
    deadline = time.monotonic() + 5
    while len(remote) < 20 and time.monotonic() < deadline:
        ros_client.executor.spin_once(timeout_sec=0.05)
    assert remote == list(range(20))


def test_best_effort_viewers_get_a_per_step_topic_at_viewer_hz_by_stamp_a_reliable_one_every_step(composed, ros_client):
    """A per-step topic whose subscribers in other processes are all best effort (live_view) goes
    out at VIEWER_HZ by its stamps: at 1 kHz stamps, the steps at multiples of 10 ms; once a
    reliable subscriber matches too (a recorder of its own), both get every step. /clock and the
    topics that are not per step keep every message."""
    from avic_ros.intra_process import RECOUNT_S
    from avic_ros.messages import wrench_stamped
    from avic_ros.topics import VIEWER_HZ
    from geometry_msgs.msg import WrenchStamped

    assert VIEWER_HZ == 100.0
    bus, (talker, listener), executor = composed
    bus.flush_after = None
    pub = bus.publisher(talker, talker.create_publisher(WrenchStamped, "/wrench", 1000))
    other = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 1000))
    viewer, texts, recorder = [], [], []
    best_effort = QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.BEST_EFFORT)
    ros_client.node.create_subscription(WrenchStamped, "/wrench", lambda m: viewer.append(
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), best_effort)
    ros_client.node.create_subscription(Int32, "/numbers", lambda m: texts.append(m.data), best_effort)
    _seal(bus)
    _spin(executor, lambda: pub.get_subscription_count() == 1 and other.get_subscription_count() == 1)

    def steps(first: int, n: int) -> None:
        for k in range(first, first + n):       # 1 kHz stamps, 0.5 ms into each period
            pub.publish(wrench_stamped(k * 1_000_000 + 500_000, [float(k)] * 6, "base_link"))
            other.publish(Int32(data=k))
        bus.flush()

    def take(until, timeout_s=5.0):
        deadline = time.monotonic() + timeout_s
        while not until() and time.monotonic() < deadline:
            ros_client.executor.spin_once(timeout_sec=0.02)

    steps(0, 100)
    take(lambda: len(viewer) >= 10 and len(texts) >= 100)
    assert viewer == [k * 10_000_000 + 500_000 for k in range(10)]     # one per 10 ms slot, its first
    assert texts == list(range(100))                                   # not a per-step topic: all
    ros_client.node.create_subscription(WrenchStamped, "/wrench", lambda m: recorder.append(
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), QoSProfile(depth=1000,
                                                                        reliability=QoSReliabilityPolicy.RELIABLE))
    _spin(executor, lambda: pub.dds.get_subscription_count() == 2)
    time.sleep(RECOUNT_S)                      # the next publish recounts
    del viewer[:]
    steps(100, 100)
    take(lambda: len(recorder) >= 100 and len(viewer) >= 100)
    expected = [k * 1_000_000 + 500_000 for k in range(100, 200)]
    assert recorder == expected and viewer == expected


def _per_step_messages():
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from avic_ros.messages import joint_state, pose_stamped, to_time, vector3_stamped, wrench_stamped

    odd = JointState()
    odd.header.frame_id, odd.name, odd.position = "x", ["a", "bb", "ccc", "dddd", "eeeee"], [1.5] * 5
    return [joint_state(1_797_897_892_496_260_977, [0.1, -0.2, 0.3], [1.0, 2.0, -3.0], [0.5, 0.25, 0.125]),
            joint_state(5, [0.1, 0.2, 0.3]), joint_state(5, [0.1, 0.2], [1.0, 2.0]), odd, JointState(),
            wrench_stamped(99, [1, 2, 3, 4, 5, 6], "ft_sensor"), wrench_stamped(7, [-1e-9, 0, 0, 0, 0, 1e9], "crâne"),
            pose_stamped(7, [0.1, 0.2]), vector3_stamped(8, [1e-3, 2.0]), Float64(data=3.25),
            String(data="contact"), String(data=""), Clock(clock=to_time(1_234_567_890_123))]


@pytest.mark.parametrize("index", range(13))
def test_cdr_lays_each_per_step_message_out_as_dds_carries_it(index):
    """avic_ros.messages.cdr against two other implementations: rclpy reads it back as the same
    message; rosbags (what reads recordings) reads it and writes the very same bytes, so it ends
    with its last field, where serialize_message's buffer may run on (up to 8 bytes past a
    JointState with an empty sequence; rosbags refuses such a message)."""
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.typesys import Stores, get_typestore

    from avic_ros.messages import cdr

    msg = _per_step_messages()[index]
    data = cdr(msg)
    assert deserialize_message(data, type(msg)) == msg
    name = f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"
    store = get_typestore(Stores.LATEST)
    assert bytes(store.serialize_cdr(store.deserialize_cdr(data, name), name)) == data
    assert len(data) <= len(serialize_message(msg))


def _constructed(cls, **fields):
    """A message as rosidl's constructor and setters make it."""
    msg = cls()
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def _unset_slots(msg, path="msg"):
    """The slots of msg and of its nested messages that hold nothing."""
    missing = []
    for slot in type(msg).__slots__:
        if not hasattr(msg, slot):
            missing.append(f"{path}.{slot}")
        elif hasattr(type(getattr(msg, slot)), "_fields_and_field_types"):
            missing += _unset_slots(getattr(msg, slot), f"{path}.{slot}")
    return missing


def test_the_per_step_builders_make_the_constructors_message_with_every_slot_set():
    """joint_state, wrench_stamped, pose_stamped and vector3_stamped skip rosidl's constructor
    and set its private slots: each equals the message the constructor and setters make, leaves
    no slot of it or its nested messages unset (a slot rosidl adds fails here), and rclpy
    serializes it as it does that message."""
    from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3, Vector3Stamped, Wrench, WrenchStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header

    from avic_ros.messages import joint_state, pose_stamped, to_time, vector3_stamped, wrench_stamped

    ns = 1_797_897_892_496_260_977

    def header(frame="base_link"):
        return Header(stamp=to_time(ns), frame_id=frame)

    pairs = [
        (joint_state(ns, np.array([0.1, -0.2, 0.3]), [1.0, 2.0, -3.0], [0.5, 0.25, 0.125]),
         _constructed(JointState, header=header(), name=["joint1", "joint2", "joint3"], position=[0.1, -0.2, 0.3],
                      velocity=[1.0, 2.0, -3.0], effort=[0.5, 0.25, 0.125])),
        (joint_state(ns, [0.1, 0.2]),
         _constructed(JointState, header=header(), name=["joint1", "joint2"], position=[0.1, 0.2])),
        (wrench_stamped(ns, np.arange(6), "ft_sensor"),
         _constructed(WrenchStamped, header=header("ft_sensor"),
                      wrench=Wrench(force=Vector3(x=0.0, y=1.0, z=2.0), torque=Vector3(x=3.0, y=4.0, z=5.0)))),
        (pose_stamped(ns, np.array([0.25, -0.5])),
         _constructed(PoseStamped, header=header(),
                      pose=Pose(position=Point(x=0.25, y=-0.5), orientation=Quaternion(w=1.0)))),
        (vector3_stamped(ns, [1e-3, 2.0, 9.0]), _constructed(Vector3Stamped, header=header(), vector=Vector3(x=1e-3, y=2.0))),
    ]
    for built, expected in pairs:
        assert type(built) is type(expected)
        assert built == expected, (built, expected)
        assert _unset_slots(built) == []
        assert serialize_message(built) == serialize_message(expected)
    assert type(pairs[0][0].position[0]) is float and pairs[0][0].position.typecode == "d"


@pytest.mark.parametrize("index", range(8))
def test_the_cdr_readers_take_the_joint_angles_force_and_point_of_a_steps_messages(index):
    """topics.joint_positions and stamped_doubles (what StepMarkers reads, no ROS) against rclpy's
    decoding of the same CDR, frame_ids and names of every length (each alignment) included."""
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from avic_ros.messages import cdr
    from avic_ros.topics import joint_positions, stamped_doubles

    msg = _per_step_messages()[index]
    data = cdr(msg)
    if isinstance(msg, JointState):
        assert joint_positions(data) == tuple(deserialize_message(data, JointState).position)
    elif isinstance(msg, WrenchStamped):
        f = deserialize_message(data, WrenchStamped).wrench.force
        assert stamped_doubles(data, 3) == (f.x, f.y, f.z)
    elif isinstance(msg, PoseStamped):
        p = deserialize_message(data, PoseStamped).pose.position
        assert stamped_doubles(data, 2) == (p.x, p.y)
    else:
        pytest.skip(f"not a step's {type(msg).__name__}")


def test_the_cdr_builders_of_the_observers_messages_are_the_messages_cdr():
    """messages' *_cdr builders, from the numbers, give the bytes cdr() gives of the message the
    node built before (and rclpy reads them back as that message); cdr() of bytes is the bytes."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64

    from avic_ros.messages import (cdr, float64_cdr, string_cdr, vector3_stamped, vector3_stamped_cdr,
                                   wrench_stamped, wrench_stamped_cdr)

    ns = 1_797_897_892_496_260_977
    pairs = [(wrench_stamped_cdr(ns, [20.5, -1e-9, 0, 0, 0, 0]), wrench_stamped(ns, [20.5, -1e-9, 0, 0, 0, 0])),
             (wrench_stamped_cdr(7, [1, 2, 3, 4, 5, 6], "crâne"), wrench_stamped(7, [1, 2, 3, 4, 5, 6], "crâne")),
             (vector3_stamped_cdr(ns, [1e-3, 2.0]), vector3_stamped(ns, [1e-3, 2.0])),
             (vector3_stamped_cdr(8, [0.25, -0.5, 9.0]), vector3_stamped(8, [0.25, -0.5, 9.0])),
             (float64_cdr(3.25), Float64(data=3.25)), (string_cdr("contact"), String(data="contact")),
             (string_cdr(""), String(data=""))]
    for data, msg in pairs:
        assert data == cdr(msg)
        assert deserialize_message(data, type(msg)) == msg
        assert cdr(data) is data
    assert deserialize_message(vector3_stamped_cdr(8, [0.25, -0.5, 9.0]), type(pairs[3][1])).vector.z == 0.0


def test_a_message_published_as_its_cdr_reaches_typed_subscribers_decoded_and_raw_ones_as_is(composed):
    """A node may publish bytes (an observers' message as its CDR): a typed composed subscriber gets
    the message, a raw one the bytes, the tap the bytes; the viewers' thinning reads its stamp."""
    from geometry_msgs.msg import WrenchStamped

    from avic_ros.messages import wrench_stamped_cdr

    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(WrenchStamped, "/wrench", 10))
    typed, raw = [], []
    bus.subscription(listener, listener.create_subscription(WrenchStamped, "/wrench", typed.append, 10),
                     typed.append, 10)
    bus.subscription(listener, listener.create_subscription(WrenchStamped, "/wrench", raw.append, 10, raw=True),
                     raw.append, 10, raw=True)
    _seal(bus)
    data = wrench_stamped_cdr(2_000_500_000, [1.5, 2, 3, 4, 5, 6.5], "ft_sensor")
    pub.publish(data)
    _spin(executor, lambda: typed and raw)
    msg = typed[0]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (2, 500_000, "ft_sensor")
    assert (msg.wrench.force.x, msg.wrench.torque.z) == (1.5, 6.5)
    assert raw == [data]
    assert pub.for_viewers(data) and not pub.for_viewers(wrench_stamped_cdr(2_001_500_000, [0] * 6))
    assert pub.for_viewers(wrench_stamped_cdr(2_010_500_000, [0] * 6))   # the next 10 ms slot


def test_a_tap_sees_every_message_on_its_topics_as_published_and_counts_as_their_subscriber(composed):
    """attach_tap: the tap gets each message published on its topics (the object itself, its topic,
    the wall clock of the publish) on the publisher's thread, before any delivery, in publish order;
    another topic's never; it counts as one subscriber of each of its topics, of no other."""
    import threading

    bus, (talker, listener), executor = composed
    numbers = bus.publisher(talker, talker.create_publisher(Int32, "/numbers", 10))
    other = bus.publisher(talker, talker.create_publisher(Int32, "/other", 10))
    delivered = []
    bus.subscription(listener, listener.create_subscription(Int32, "/numbers", delivered.append, 10),
                     delivered.append, 10)

    class Tap:
        topics = frozenset({"/numbers", "/text"})

        def __init__(self):
            self.seen = []

        def offer(self, topic, msg, time_ns):
            self.seen.append((topic, msg, time_ns, threading.get_ident(), len(delivered)))

        def pump(self):
            pass

    tap = Tap()
    bus.attach_tap(tap)
    _seal(bus)
    assert bus.subscriber_count("/numbers") == 2 and bus.subscriber_count("/text") == 1
    assert bus.subscriber_count("/other") == 0 and numbers.get_subscription_count() == 2
    before = time.time_ns()
    sent = [Int32(data=k) for k in range(3)]
    for msg in sent:
        numbers.publish(msg)
    other.publish(Int32(data=9))
    after = time.time_ns()
    assert [(t, m) for t, m, *_ in tap.seen] == [("/numbers", m) for m in sent]
    assert all(a is b for (_, a, *_), b in zip(tap.seen, sent))
    stamps = [ns for _, _, ns, _, _ in tap.seen]
    assert before <= stamps[0] <= stamps[1] <= stamps[2] <= after
    assert {ident for *_, ident, _ in tap.seen} == {threading.get_ident()}   # the publisher's thread
    assert [n for *_, n in tap.seen] == [0, 0, 0]                            # before any delivery
    _spin(executor, lambda: len(delivered) == 3)


def test_each_flush_pumps_the_tap_on_the_flushing_thread_after_the_dds_copies(composed):
    """The observers' slot: every flush (the flush topic delivered, in the executor; a cycle
    thread's own flush) ends with the tap's pump() on the flushing thread, the outbox sent by then;
    the chain's recording writes there, not on a thread of its own."""
    import threading

    bus, (talker, listener), executor = composed
    pub = bus.publisher(talker, talker.create_publisher(Int32, "/flush", 10))
    local = []
    bus.subscription(listener, listener.create_subscription(Int32, "/flush", local.append, 10), local.append, 10)

    class Tap:
        topics = frozenset({"/flush"})

        def __init__(self):
            self.offered, self.pumps = 0, []

        def offer(self, topic, msg, time_ns):
            self.offered += 1

        def pump(self):
            self.pumps.append((threading.get_ident(), self.offered, len(bus.outbox)))

    tap = Tap()
    bus.attach_tap(tap)
    _seal(bus)
    for k in range(3):
        pub.publish(Int32(data=k))
        _spin(executor, lambda k=k: len(local) == k + 1)
    assert tap.pumps == [(threading.get_ident(), k + 1, 0) for k in range(3)]   # the executor: this thread
    flusher = threading.Thread(target=bus.flush)
    flusher.start()
    flusher.join(5)
    assert len(tap.pumps) == 4 and tap.pumps[-1][0] not in (threading.get_ident(), None)
