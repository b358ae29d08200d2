"""live_view (avic_sim/live_view.py, avic_sim/nodes/live_view.py) and the scene it draws
(avic_control/scene.py): the decimation, the markers' numbers, and a live lockstep run watched by
an independent Foxglove WebSocket client (test/foxglove_ws_client.py, from the protocol's spec)
whose decoded messages are what the recorder wrote for the same stamps, with the server bound to
loopback only and the run's metrics those of the batch run."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ros_processes import NODE_MODULES, REPO_ROOT, tcp_listening

from avic_control.scenario import load_scenario
from avic_control.scene import FORCE_SCALE_M_PER_N, Scene
from avic_sim.live_view import is_loopback
from avic_sim.recording.schemas import is_stamped
from avic_control.timebase import Decimator

MS = 1_000_000


# --- pure parts --------------------------------------------------------------------------------

def test_decimator_passes_the_first_message_of_each_slot_by_stamp():
    d = Decimator(100.0)   # 10 ms slots
    stamps = [0, 1 * MS, 9 * MS, 10 * MS, 10 * MS, 11 * MS, 25 * MS, 30 * MS]
    assert [s for s in stamps if d.due(s)] == [0, 10 * MS, 25 * MS, 30 * MS]   # a resent 10 ms goes once
    assert d.due(5 * MS)             # back in time (a replay started again): a new slot
    every = Decimator(0.0)
    assert all(every.due(s) for s in (0, 0, 1, 1))
    with pytest.raises(ValueError):
        Decimator(-1.0)


def test_stamped_types_and_loopback_addresses():
    assert is_stamped("sensor_msgs/msg/JointState") and is_stamped("rosgraph_msgs/msg/Clock")
    assert not is_stamped("std_msgs/msg/Float64") and not is_stamped("std_msgs/msg/String")
    assert is_loopback("127.0.0.1") and is_loopback("127.3.2.1") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.1") and not is_loopback("localhost")


def test_the_scene_draws_the_arm_by_forward_kinematics():
    scene = Scene.from_scenario(load_scenario("flat"))
    q = np.array([0.3, 1.1, -0.7])
    prims = {p.name: p for p in scene.primitives(q, x_c=(0.16, 0.05), f_tool=(-20.0, 1.0, 0.0))}
    L = scene.arm.lengths
    phi = np.cumsum(q)
    joints = [np.zeros(2)]
    for i in range(3):
        joints.append(joints[-1] + L[i] * np.array([math.cos(phi[i]), math.sin(phi[i])]))
    links = np.array(prims["links"].points)
    assert links.shape == (4, 3) and np.allclose(links[:, 2], 0.0)
    assert np.allclose(links[:, :2], joints, atol=1e-12)              # every link end = FK of its chain
    assert np.allclose(links[-1, :2], scene.arm.fk(q), atol=1e-12)   # the tip = eq. 1
    assert np.allclose(np.array(prims["joints"].points)[:, :2], joints[:3])   # base + joints, not the tip
    assert np.allclose(prims["tool"].points[0][:2], scene.arm.fk(q))
    assert prims["x_c"].points[0] == (0.16, 0.05, 0.0)
    tail, head = np.array(prims["force"].points)
    assert np.allclose(tail[:2], scene.arm.fk(q))
    assert np.allclose(head[:2] - tail[:2], FORCE_SCALE_M_PER_N * np.array([20.0, -1.0]))   # f_e = -f_tool
    assert "force" not in {p.name for p in scene.primitives(q, f_tool=(0.0, 0.0))}        # no contact, no arrow
    assert {p.kind for p in prims.values()} == {"line_strip", "sphere_list", "cube", "sphere", "arrow"}


def test_the_scene_draws_the_surface_with_its_crack_or_burr_along_the_path():
    crack = load_scenario("crack")
    surface = Scene.from_scenario(crack).surface
    pts = np.array(surface.polyline(-0.2, 0.2))
    depth = crack.surface["depth_m"]
    n = surface.normal
    offsets = (pts - surface.origin) @ n      # along the inward normal
    assert len(pts) == 6                        # before, in and after the groove: 3 pieces, 2 points each
    assert np.allclose(offsets, [0, 0, depth, depth, 0, 0])
    s = (pts - surface.origin) @ surface.tangent
    assert np.allclose(s, [-0.2, surface.s_start, surface.s_start, surface.s_end, surface.s_end, 0.2])
    burr = Scene.from_scenario(load_scenario("burr")).surface
    assert np.allclose((np.array(burr.polyline(-0.2, 0.2)) - burr.origin) @ burr.normal,
                       [0, 0, burr.step, burr.step, 0, 0]) and burr.step < 0   # a bump: out of the material
    flat = Scene.from_scenario(load_scenario("flat"))
    assert len(flat.surface_points) == 2
    # the profile covers the run's path: the contact point's s over the run, with the margin
    trajectory = load_scenario("flat").trajectory
    end = np.asarray(trajectory["start_m"]) + np.asarray(trajectory["velocity_m_s"]) * 10.0
    s_path = [flat.surface.coordinate(p) for p in (trajectory["start_m"], end)]
    s_drawn = [flat.surface.coordinate(p[:2]) for p in flat.surface_points]
    assert min(s_drawn) < min(s_path) and max(s_drawn) > max(s_path)


def _marker_array(ns, prims):
    """The MarkerArray marker_array_cdr lays out, built with rclpy's message classes."""
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    from avic_ros.messages import MARKER_TYPES, to_time

    out = MarkerArray()
    for prim in prims:
        m = Marker(ns=prim.name, id=0, type=MARKER_TYPES[prim.kind], action=Marker.ADD)
        m.header.stamp, m.header.frame_id = to_time(ns), "base_link"
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in prim.scale)
        m.color = ColorRGBA(r=prim.color[0], g=prim.color[1], b=prim.color[2], a=prim.color[3])
        if prim.kind in ("sphere", "cube"):
            m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in prim.points[0])
        else:
            m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in prim.points]
        out.markers.append(m)
    return out


@pytest.mark.parametrize("scenario, force", [("crack", (-20.0, 0.0)), ("flat", None)])
def test_marker_array_cdr_is_the_marker_arrays_cdr_and_carries_the_primitives(scenario, force):
    """marker_array_cdr, packed from the numbers, against rclpy (it reads it back as the array
    the message classes make, as it reads its own serialization of that array: the same up to
    padding, which rclpy's does not zero) and rosbags (it reads it and writes the very same
    bytes); the markers carry the primitives."""
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.typesys import Stores, get_typestore
    from visualization_msgs.msg import Marker, MarkerArray

    from avic_ros.messages import marker_array_cdr

    prims = Scene.from_scenario(load_scenario(scenario)).primitives([0.3, 1.1, -0.7], x_c=(0.16, 0.05), f_tool=force)
    data = marker_array_cdr(1_234_000_000, prims)
    expected = serialize_message(_marker_array(1_234_000_000, prims))
    msg = deserialize_message(data, MarkerArray)
    assert msg == deserialize_message(expected, MarkerArray) and len(data) <= len(expected)
    store = get_typestore(Stores.LATEST)
    assert bytes(store.serialize_cdr(store.deserialize_cdr(data, "visualization_msgs/msg/MarkerArray"),
                                     "visualization_msgs/msg/MarkerArray")) == data
    assert [m.ns for m in msg.markers] == [p.name for p in prims]
    by_ns = {m.ns: m for m in msg.markers}
    assert by_ns["links"].type == Marker.LINE_STRIP and len(by_ns["links"].points) == 4
    assert by_ns["tool"].type == Marker.CUBE and ("force" in by_ns) == (force is not None)
    assert (by_ns["x_c"].pose.position.x, by_ns["x_c"].pose.position.y) == (0.16, 0.05)
    assert all(m.header.frame_id == "base_link" and m.header.stamp.sec == 1 and m.header.stamp.nanosec == 234_000_000
               and m.pose.orientation.w == 1.0 and m.color.a == 1.0 for m in msg.markers)


# --- a live run --------------------------------------------------------------------------------

def start(group, exe, *params):
    module = "avic_sim.nodes.live_view" if exe == "live_view" else NODE_MODULES[exe]
    args = ["--ros-args", "--params-file", str(REPO_ROOT / "config" / f"{exe}.yaml")]
    for p in params:
        args += ["-p", p]
    return group.start_module(exe, module, *args)


def recorded(mcap, topics):
    """{topic: {stamp ns: (set of raw CDR payloads, decoded message)}} of a recording."""
    from avic_ros.topics import stamp_ns
    from avic_sim.recording.reader import iter_messages, iter_raw_messages

    out = {t: {} for t in topics}
    for _, channel, msg in iter_raw_messages(mcap, topics):
        out[channel.topic].setdefault(stamp_ns(msg.data), [set(), None])[0].add(bytes(msg.data))
    for m in iter_messages(mcap, topics):
        h = m.message.header.stamp
        out[m.topic][h.sec * 1_000_000_000 + h.nanosec][1] = m.message
    return out


@pytest.mark.parametrize("publish_hz", [100.0, 0.0], ids=["100Hz", "every-message"])
def test_a_foxglove_client_sees_what_the_recorder_wrote(ros_processes, tmp_path, publish_hz):
    """A lockstep crack run (1 kHz, 2 s) with live_view, watched by an independent client from the
    first step (plant_sim waits for /live_view/ready as run_sim.sh --live has it do): the advertised channels are the graph's topics with the recorder's schemas; every
    /wrench, /joint_states and /markers it gets, decoded with the advertised schema, is what the
    recorder wrote for that stamp (the very bytes); at 100 Hz exactly the steps at multiples of
    10 ms, each once. The server listens on 127.0.0.1 only, and the metrics are the batch run's."""
    from foxglove_ws_client import FoxgloveClient
    from test_ros_graph import assert_batch_metrics

    from avic_ros.topics import MARKERS, OPTIONAL_TOPICS, TOPICS, stamp_ns
    from avic_sim.recording.schemas import cdr_decoder, message_definition

    duration, scenario = 2.0, "crack"
    mcap = tmp_path / "run.mcap"
    common = [f"scenario:={scenario}", f"stop_after_s:={duration}"]
    viewer = start(ros_processes, "live_view", *common, "port:=0", f"publish_hz:={publish_hz}")
    url = viewer.wait_for_output(r"serving (ws://\S+)", 60).group(1)
    port = int(url.rsplit(":", 1)[1])
    assert url.startswith("ws://127.0.0.1:")
    # bound to loopback only: its one listening socket is 127.0.0.1:port, nothing on 0.0.0.0 or ::
    assert tcp_listening(viewer.pid) == [("127.0.0.1", port)]

    topics = {**TOPICS, **OPTIONAL_TOPICS, MARKERS: "visualization_msgs/msg/MarkerArray"}
    with FoxgloveClient(url) as client:
        assert client.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
        channels = client.wait_for_topics(topics, 10)
        assert client.server_info is not None and client.server_info["op"] == "serverInfo"
        for topic, type_name in topics.items():   # the recorder's schemas, CDR
            c = channels[topic]
            assert (c.encoding, c.schema_name, c.schema_encoding) == ("cdr", type_name, "ros2msg"), c
            assert c.schema == message_definition(type_name)
        client.subscribe(channels[t] for t in ("/wrench", "/joint_states", MARKERS))
        time.sleep(0.5)   # the subscription reaches the server before step 0

        procs = [start(ros_processes, "recorder", *common, f"output:={mcap}", "controller:=avic", "ik:=dls"),
                 start(ros_processes, "ft_sensor_driver", *common),
                 start(ros_processes, "impedance_controller", *common, "controller:=avic"),
                 start(ros_processes, "ik_resolver", *common, "ik:=dls"),
                 start(ros_processes, "plant_sim", *common,
                       'wait_ready:=["/recorder/ready", "/live_view/ready"]')]
        got = {"/wrench": [], "/joint_states": [], MARKERS: []}
        deadline = time.monotonic() + 150
        while not client.closed and time.monotonic() < deadline:   # the viewer ends with the run
            m = client.recv(1.0)
            if m is not None:
                got[m.channel.topic].append(m)
        assert client.closed, "the viewer did not end with the run"
        assert not any(s.get("level", 0) >= 2 for s in client.statuses), client.statuses   # refused nothing
    for p in reversed(procs):
        assert p.wait(60) == 0, f"{p.name} failed:\n{p.stderr()[-2000:]}\n{p.stdout()[-2000:]}"
    assert viewer.wait(30) == 0, viewer.stderr()[-2000:]

    rec = recorded(mcap, ["/wrench", "/joint_states", "/commanded_pose"])
    steps = round(duration * 1000) + 1
    for topic in ("/wrench", "/joint_states"):
        msgs = got[topic]
        stamps = [stamp_ns(m.payload) for m in msgs]
        assert stamps == sorted(stamps), topic     # in order; every message: a resent step comes again
        # plant_sim held step 0 until /live_view/ready (every marker topic matched): the viewer sees
        # the run from its start, but for what best effort loses (without the wait, a publisher
        # matched it as late as the last step of a full suite run on 2 cores)
        assert len(stamps) >= 5 and stamps[0] <= 100 * MS, (topic, len(stamps), stamps[:3])
        after = [k * MS for k in range(steps) if k * MS > stamps[0] and (not publish_hz or k % 10 == 0)]
        stamps = sorted(set(stamps))
        if publish_hz:   # at most one a 10 ms slot: the first that came, the step at the multiple unless it was lost
            assert len({s // (10 * MS) for s in stamps}) == len(stamps), (topic, [s / MS for s in stamps])
            off = [s / MS for s in stamps[1:] if s % (10 * MS)]
            assert len(off) <= 0.5 * len(stamps), (topic, off)
        # best effort: a viewer starved of CPU loses messages, the loop none (here, 2 cores: 100 Hz got
        # 90-100 % of its steps, every message 88 %)
        assert len(stamps) - 1 >= 0.5 * len(after), (topic, len(stamps), len(after))
        c = msgs[0].channel
        decode = cdr_decoder(c.schema_name, c.schema)   # from what was advertised
        for m in msgs:                                 # a resent step comes twice: each against its own stamp
            ns = stamp_ns(m.payload)
            raw, message = rec[topic][ns]
            assert m.payload in raw, (topic, ns)       # the very bytes the recorder wrote for this stamp
            live = decode(m.payload)
            if topic == "/wrench":
                assert (live.wrench.force.x, live.wrench.force.y, live.wrench.torque.z) == \
                       (message.wrench.force.x, message.wrench.force.y, message.wrench.torque.z)
            else:
                assert list(live.position) == list(message.position) and list(live.velocity) == list(message.velocity)
            assert live.header.frame_id == message.header.frame_id

    # /markers: one per /commanded_pose sent, the arm at that step's recorded joint angles (FK)
    markers = got[MARKERS]
    assert len(markers) >= 5, len(markers)
    decode = cdr_decoder(markers[0].channel.schema_name, markers[0].channel.schema)
    scene = Scene.from_scenario(load_scenario(scenario))
    for m in markers[:: max(1, len(markers) // 20)]:
        arr = decode(m.payload)
        by_ns = {mk.ns: mk for mk in arr.markers}
        stamp = arr.markers[0].header.stamp
        ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        q = rec["/joint_states"][ns][1].position
        pose = rec["/commanded_pose"][ns][1].pose.position
        links = np.array([(p.x, p.y) for p in by_ns["links"].points])
        assert np.allclose(links, scene.arm.link_points(np.array(q)), atol=1e-12)
        assert (by_ns["x_c"].pose.position.x, by_ns["x_c"].pose.position.y) == (pose.x, pose.y)

    # the recording has the arm too: the recorder's /markers at 50 Hz of the steps (markers_hz),
    # each the arm at its step's recorded joint angles, x_c the recorded command
    from avic_sim.recording.reader import iter_messages

    written = [m.message for m in iter_messages(mcap, topics=[MARKERS])]
    stamps = [a.markers[0].header.stamp.sec * 1_000_000_000 + a.markers[0].header.stamp.nanosec for a in written]
    assert stamps == [k * 20 * MS for k in range(steps // 20 + 1)], stamps[:5]
    for arr, ns in zip(written, stamps):
        by_ns = {mk.ns: mk for mk in arr.markers}
        links = np.array([(p.x, p.y) for p in by_ns["links"].points])
        assert np.allclose(links, scene.arm.link_points(np.array(rec["/joint_states"][ns][1].position)), atol=1e-12)
        pose = rec["/commanded_pose"][ns][1].pose.position
        assert (by_ns["x_c"].pose.position.x, by_ns["x_c"].pose.position.y) == (pose.x, pose.y)

    assert_batch_metrics(mcap, scenario, "avic", "dls", duration)   # the loop did not notice the viewer


# --- the Foxglove layout -----------------------------------------------------------------------

HEADERLESS = {"/ik_resolver/manipulability"}
"""Plotted topics whose type (std_msgs/Float64) has no header: no header stamp to plot them on."""


PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
              "int64", "uint64", "string", "wstring"}


def _ros2msg_fields(schema_text: str) -> dict:
    """{type name: {field: (type, is_array)}} of a ros2msg schema as MCAP holds it: the top-level
    definition (key "") then each `MSG: pkg/Name` section; constants and comments left out."""
    import re

    types, name = {"": {}}, ""
    for line in schema_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("==="):
            continue
        if line.startswith("MSG: "):
            name = line[5:].strip()
            types[name] = {}
            continue
        kind, field = re.split(r"\s+", line)[:2]
        if "=" in field or "=" in kind:
            continue
        array = kind.endswith("]")
        types[name][field] = (re.sub(r"\[[^]]*\]$", "", kind), array)
    return types


def _resolve(path: str, fields: dict) -> str:
    """The primitive type a Foxglove message path's fields (`a.b[0].c`, math modifiers `@x` left
    out) name in the top-level type `fields[""]`; AssertionError naming the first that is missing."""
    import re

    kind = ""
    for part in path.split("."):
        if part.startswith("@"):
            continue
        m = re.fullmatch(r"(\w+)(\[\d+\])?", part)
        assert m, (path, part)
        assert kind in fields and m.group(1) in fields[kind], (path, part, sorted(fields.get(kind, {})))
        kind, array = fields[kind][m.group(1)]
        assert bool(m.group(2)) == array, (path, part, "indexed" if m.group(2) else "an array")
        if kind not in PRIMITIVES:                      # a message type, maybe by its short name
            kind = kind if kind in fields else next(t for t in fields if t.endswith("/" + kind))
    assert kind in PRIMITIVES - {"string", "wstring"}, (path, kind)
    return kind


def test_the_foxglove_layout_opened_on_a_recording_plots_on_its_header_stamps(ros_processes, tmp_path):
    """config/foxglove_layout.json against a lockstep flat run of the graph (3.6 s): every panel of
    the tree is configured; every topic a panel shows is in the recording (/diagnostics, which no
    sim node publishes, is one the recorder takes when published); every plotted path resolves
    against the recorded ros2msg schema to a number; every series of a stamped type is placed on
    the header stamp (`timestampMethod: headerStamp`), the manipulability (no header) on its log
    time, which is its step's (recording.run_clock); so the stiffness switch at 3.5 s is at 3.5 s
    where Foxglove draws it (stamp less the file's first log time), though the run took longer on
    the wall clock, which the publish times hold."""
    import json

    from mcap.reader import make_reader

    from avic_ros.topics import MARKERS, OPTIONAL_TOPICS
    from avic_sim.recording.reader import iter_messages

    duration, mcap = 3.6, tmp_path / "run.mcap"
    common = ["scenario:=flat", f"stop_after_s:={duration}"]
    procs = [start(ros_processes, "recorder", *common, f"output:={mcap}", "controller:=avic", "ik:=dls"),
             start(ros_processes, "ft_sensor_driver", *common),
             start(ros_processes, "impedance_controller", *common, "controller:=avic"),
             start(ros_processes, "ik_resolver", *common, "ik:=dls"),
             start(ros_processes, "plant_sim", *common)]
    for p in reversed(procs):
        assert p.wait(300) == 0, f"{p.name} failed:\n{p.stderr()[-2000:]}\n{p.stdout()[-2000:]}"
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.id: s for s in summary.schemas.values()}
    recorded = {c.topic: _ros2msg_fields(schemas[c.schema_id].data.decode()) for c in summary.channels.values()}

    doc = json.loads((REPO_ROOT / "config" / "foxglove_layout.json").read_text())

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    panels = leaves(doc["layout"])
    assert sorted(panels) == sorted(doc["configById"])
    config = doc["configById"]
    assert {p.split("!")[0] for p in panels} == {"3D", "Plot", "DiagnosticSummary"}
    assert [t for t, v in config["3D!arm"]["topics"].items() if v["visible"]] == [MARKERS] and MARKERS in recorded
    assert config["3D!arm"]["followTf"] == "base_link"
    frames = {m.header.frame_id for m in next(iter_messages(mcap, [MARKERS])).message.markers}
    assert frames == {"base_link"}
    diagnostics = config["DiagnosticSummary!diagnostics"]["topicToRender"]
    assert diagnostics in recorded or diagnostics in OPTIONAL_TOPICS
    plotted, methods = set(), {}
    for pid in panels:
        for series in config[pid].get("paths", []):
            value = series["value"]
            topic = max((t for t in recorded if value.startswith(t + ".")), key=len, default=None)
            assert topic is not None, f"{value}: no recorded topic"
            _resolve(value[len(topic) + 1:], recorded[topic])
            plotted.add(topic)
            stamped = "header" in recorded[topic][""]
            assert stamped != (topic in HEADERLESS), topic
            methods[value] = series["timestampMethod"]
            assert series["timestampMethod"] == ("headerStamp" if stamped else "receiveTime"), value
            assert config[pid]["isSynced"] is True     # one time base: the run's
    assert plotted == {"/wrench", "/impedance_controller/desired_wrench", "/impedance_controller/force_error",
                       "/impedance_controller/psi", "/ik_resolver/manipulability", "/joint_states"}
    assert sum(m == "headerStamp" for m in methods.values()) == 11

    # the stiffness switch (10000 -> 8000 N/m at 3.5 s): f_e, held at f_d = 20 N since the contact,
    # falls (towards 16 N) from the message stamped 3.5 s on, which Foxglove draws at its stamp (or
    # log time) less the file's first log time: 3.5 s; the publish times are the wall clock (ns
    # since 1970), the run's 3.6 s spread over the seconds it took
    wrench = sorted(((m.message.header.stamp.sec * 10**9 + m.message.header.stamp.nanosec, m.log_time_ns,
                      m.publish_time_ns, -m.message.wrench.force.x) for m in iter_messages(mcap, ["/wrench"])))
    stamps, logs, wall, f_e = (np.array(c) for c in zip(*wrench))
    held = stamps >= 2 * 10**9
    k = int(np.flatnonzero(held & (f_e < 19.5))[0])
    assert stamps[k] == 3_500_000_000 and np.all(np.abs(f_e[held & (stamps < stamps[k])] - 20.0) < 0.5)
    assert f_e[k + 2] < 16.5
    first_log = summary.statistics.message_start_time
    assert stamps[k] - first_log == 3_500_000_000 and np.array_equal(logs, stamps) and stamps[-1] == duration * 1e9
    assert wall[k] > 1.6e18 and wall[-1] - wall[0] > 0
    manipulability = {m.log_time_ns for m in iter_messages(mcap, ["/ik_resolver/manipulability"])}
    # each at a step's time (its own, or the next one's if the next step's first message came first)
    assert manipulability <= set(stamps.tolist()) and len(manipulability) > 0.9 * len(set(stamps.tolist()))
