"""Transport alone: the avic graph's topics, types and publish counts per step, with trivial nodes.

    .venv/bin/python bench/ring_graph.py [--steps 2000] [--raw] [--recorder] [--lean]
                                         [--groups "driver|ft,imp,ik"] [--cpus 0]

A driver (plant_sim's place) publishes /clock, /joint_states, /ft_sensor/raw for step k and
waits for /joint_command of step k, like plant_sim in lockstep; three relays do no work but
keep the graph's pattern (ft: /joint_states + /ft_sensor/raw -> /wrench; imp: /wrench -> five
topics; ik: /joint_states + /commanded_pose -> /joint_command + manipulability), and every node
subscribes /clock as rclpy's TimeSource does with use_sim_time (best effort, depth 1). That is
11 messages published per step, 4 processes, 4 hops on the critical path, on
rclpy.experimental.EventsExecutor with the avic loopback-only Fast DDS environment.

--raw: publish pre-serialized CDR bytes and subscribe raw=True (no Python <-> C message
conversion on either side); --recorder: a fifth process subscribing every topic raw (like the
recorder, writing nothing); --lean: only the six messages the loop needs (no /clock, imp
publishes /commanded_pose only, ik /joint_command only); --groups: which roles share a process
("|" between processes, "," inside one; "driver,ft,imp,ik" = one process on one executor, DDS
still in between: rclpy has no intra-process communication); --cpus: taskset every process;
--gc-freeze: gc.freeze() after start-up (measured: no effect on the cycle).
Prints the cycle (publish of step k -> its /joint_command, driver wall time) p50/p99 and the
real-time factor; exits 0 whatever they are.
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avic_ros.topics import stamp_ns  # noqa: E402

ROLES = ("driver", "ft", "imp", "ik")
IMP_TOPICS = ("/commanded_pose", "/impedance_controller/desired_wrench", "/impedance_controller/force_error",
              "/impedance_controller/psi", "/impedance_controller/mode")


def _msgs():
    """Topic -> (type, prototype message) as the avic nodes build them."""
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64, String

    from avic_ros.messages import joint_state, pose_stamped, vector3_stamped, wrench_stamped
    from avic_ros.topics import SENSOR_FRAME
    from geometry_msgs.msg import PoseStamped, Vector3Stamped, WrenchStamped
    from sensor_msgs.msg import JointState

    q = [0.1, 0.2, 0.3]
    return {
        "/clock": (Clock, Clock()),
        "/joint_states": (JointState, joint_state(0, q, q, q)),
        "/ft_sensor/raw": (WrenchStamped, wrench_stamped(0, [1.0] * 6, SENSOR_FRAME)),
        "/wrench": (WrenchStamped, wrench_stamped(0, [1.0] * 6)),
        "/commanded_pose": (PoseStamped, pose_stamped(0, [0.1, 0.2])),
        "/impedance_controller/desired_wrench": (WrenchStamped, wrench_stamped(0, [20.0, 0, 0, 0, 0, 0])),
        "/impedance_controller/force_error": (Vector3Stamped, vector3_stamped(0, [0.1, 0.2])),
        "/impedance_controller/psi": (Vector3Stamped, vector3_stamped(0, [0.1, 0.2])),
        "/impedance_controller/mode": (String, String(data="contact")),
        "/joint_command": (JointState, joint_state(0, q, q)),
        "/ik_resolver/manipulability": (Float64, Float64(data=0.01)),
    }


def _stamp(msg) -> int:
    st = msg.header.stamp if hasattr(msg, "header") else msg.clock
    return st.sec * 1_000_000_000 + st.nanosec


class Out:
    """One publisher that sends its topic's prototype stamped with a step (typed or raw CDR)."""

    def __init__(self, node, topic: str, msgs: dict, raw: bool):
        from rclpy.serialization import serialize_message

        typ, proto = msgs[topic]
        self.pub = node.create_publisher(typ, topic, 10)
        self.proto = proto
        self.raw = raw
        self.stamped = hasattr(proto, "header") or hasattr(proto, "clock")
        self.cdr = serialize_message(proto)

    def send(self, ns: int) -> None:
        sec, nsec = divmod(ns, 1_000_000_000)
        if self.raw:
            data = self.cdr
            if self.stamped:
                data = data[:4] + sec.to_bytes(4, "little", signed=True) + nsec.to_bytes(4, "little") + data[12:]
            self.pub.publish(data)
        else:
            if self.stamped:
                st = self.proto.header.stamp if hasattr(self.proto, "header") else self.proto.clock
                st.sec, st.nanosec = sec, nsec
            self.pub.publish(self.proto)


def build_node(role: str, args, msgs: dict, result: dict):
    from rclpy.node import Node
    from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy

    node = Node(f"ring_{role}")
    raw = args.raw
    stamp = _raw_stamp if raw else _stamp

    def sub(topic, cb, qos=10):
        return node.create_subscription(msgs[topic][0], topic, cb, qos, raw=raw)

    if role != "rec" and not args.lean:  # rclpy's TimeSource with use_sim_time: true
        node.create_subscription(msgs["/clock"][0], "/clock", lambda m: None,
                                 QoSProfile(depth=1, reliability=QoSReliabilityPolicy.BEST_EFFORT), raw=raw)
    if role == "ft":
        out = Out(node, "/wrench", msgs, raw)
        seen = {"js": -1, "raw": -1, "out": -1}

        def on(kind):
            def cb(m):
                seen[kind] = stamp(m)
                if seen["js"] == seen["raw"] > seen["out"]:
                    seen["out"] = seen["js"]
                    out.send(seen["out"])
            return cb
        sub("/joint_states", on("js"))
        sub("/ft_sensor/raw", on("raw"))
    elif role == "imp":
        outs = [Out(node, t, msgs, raw) for t in (IMP_TOPICS[:1] if args.lean else IMP_TOPICS)]

        def on_wrench(m):
            ns = stamp(m)
            for o in outs:
                o.send(ns)
        sub("/wrench", on_wrench)
    elif role == "ik":
        cmd, manip = Out(node, "/joint_command", msgs, raw), Out(node, "/ik_resolver/manipulability", msgs, raw)
        state = {"js": -1}

        def on_pose(m):
            ns = stamp(m)
            cmd.send(ns)
            if not args.lean:
                manip.send(ns)
        sub("/joint_states", lambda m: state.__setitem__("js", stamp(m)))
        sub("/commanded_pose", on_pose)
    elif role == "rec":
        qos = QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.RELIABLE, history=QoSHistoryPolicy.KEEP_LAST)
        counts = dict.fromkeys(msgs, 0)
        for topic, (typ, _) in msgs.items():
            node.create_subscription(typ, topic, lambda d, t=topic: counts.__setitem__(t, counts[t] + 1), qos,
                                     raw=True)
    elif role == "driver":
        outs = [Out(node, t, msgs, raw) for t in ("/clock", "/joint_states", "/ft_sensor/raw")[args.lean:]]
        period = 1_000_000
        n_rec = 1 if args.recorder else 0
        need = {"/joint_states": 2 + n_rec, "/ft_sensor/raw": 1 + n_rec, "/wrench": 1 + n_rec,
                "/commanded_pose": 1 + n_rec, "/joint_command": 1 + n_rec,
                "/impedance_controller/mode": n_rec, "/clock": 0 if args.lean else 4}
        st = {"k": 0, "sent": 0.0, "ready": None, "started": False, "t0": None, "resends": 0}
        cycles = []
        warm = args.warmup

        def send():
            st["sent"] = time.monotonic()
            ns = st["k"] * period
            for o in outs:
                o.send(ns)

        def on_cmd(m):
            if not st["started"] or stamp(m) != st["k"] * period:
                return
            cycles.append(time.monotonic() - st["sent"])
            st["k"] += 1
            if st["k"] == warm:
                st["t0"] = time.monotonic()
                st["t0_ns"] = time.monotonic_ns()
            if st["k"] >= args.steps + warm:
                wall = time.monotonic() - st["t0"]
                import numpy as np
                c = np.array(cycles[warm:]) * 1e3
                result.update(steps=args.steps, wall_s=round(wall, 4), rtf=round(args.steps * 1e-3 / wall, 4),
                              p50_ms=round(float(np.percentile(c, 50)), 4),
                              p99_ms=round(float(np.percentile(c, 99)), 4),
                              max_ms=round(float(c.max()), 4), resends=st["resends"],
                              t0_ns=st["t0_ns"], t1_ns=time.monotonic_ns())
                done.set_result(True)
                return
            send()
        node.create_subscription(msgs["/joint_command"][0], "/joint_command", on_cmd, 10, raw=raw)
        from rclpy.clock import Clock, ClockType
        wall_clock = Clock(clock_type=ClockType.STEADY_TIME)

        def poll():
            if st["started"]:
                if time.monotonic() - st["sent"] > 0.2 and not done.done():
                    st["resends"] += 1
                    send()
                return
            ok = all(node.count_subscribers(t) >= c for t, c in need.items()) and \
                node.count_publishers("/joint_command") >= 1
            if not ok:
                st["ready"] = None
                return
            if st["ready"] is None:
                st["ready"] = time.monotonic()
            if time.monotonic() - st["ready"] >= 0.5:
                st["started"] = True
                send()
        from rclpy.task import Future
        done = Future()
        node.done = done
        node.create_timer(0.05, poll, clock=wall_clock)
    return node


def node_main(args) -> int:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    if args.gc_freeze:
        import gc
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's generations
    msgs = _msgs()
    result: dict = {}
    roles = args.role.split(",")
    nodes = [build_node(r, args, msgs, result) for r in roles]
    ex = EventsExecutor()
    for n in nodes:
        ex.add_node(n)
    done = next((n.done for n in nodes if hasattr(n, "done")), Future())
    deadline = time.monotonic() + args.max_wall
    while not stop and not done.done() and time.monotonic() < deadline:
        ex.spin_until_future_complete(done, timeout_sec=0.1)
    if result:
        print("ring: " + json.dumps(result), flush=True)
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    rclpy.try_shutdown()
    return 0


def run_ring(steps: int = 2000, raw: bool = False, recorder: bool = False, groups: str = "driver|ft|imp|ik",
             lean: bool = False, cpus: str | None = None, warmup: int = 200, cpu_sampler=None,
             gc_freeze: bool = False) -> dict:
    """Start the ring's processes (groups: roles per process, '|' between processes; the one with
    the driver is started last); return the driver's result."""
    from avic_ros.env import ros_environment

    env = ros_environment(None)
    procs_roles = [g for g in groups.split("|") if g]
    if recorder:
        procs_roles.insert(0, "rec")
    procs_roles.sort(key=lambda g: "driver" in g.split(","))
    if not any("driver" in g.split(",") for g in procs_roles):
        raise ValueError("one process must hold the driver")
    common = ["--steps", str(steps), "--warmup", str(warmup)] + (["--raw"] if raw else []) + \
        (["--recorder"] if recorder else []) + (["--lean"] if lean else []) + (["--gc-freeze"] if gc_freeze else [])
    prefix = ["taskset", "-c", cpus] if cpus else []
    procs = [subprocess.Popen(prefix + [sys.executable, __file__, "--role", g] + common, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for g in procs_roles]
    if cpu_sampler is not None:
        cpu_sampler.watch({g: p.pid for g, p in zip(procs_roles, procs)})
    try:
        out, _ = procs[-1].communicate(timeout=120)
    finally:
        for p in procs[:-1]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs[:-1]:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    line = next((ln for ln in out.splitlines() if ln.startswith("ring: ")), None)
    if line is None:
        return {"error": out[-1500:]}
    return json.loads(line[6:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--steps", type=int, default=2000, help="measured steps (after --warmup)")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--raw", action="store_true")
    ap.add_argument("--recorder", action="store_true")
    ap.add_argument("--lean", action="store_true")
    ap.add_argument("--gc-freeze", action="store_true", help="gc.freeze() after start-up in every process")
    ap.add_argument("--groups", default="driver|ft|imp|ik")
    ap.add_argument("--cpus", help="taskset CPU list for every process, e.g. 0")
    ap.add_argument("--max-wall", type=float, default=120.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role:
        return node_main(args)
    res = run_ring(args.steps, args.raw, args.recorder, args.groups, args.lean, args.cpus, args.warmup,
                   gc_freeze=args.gc_freeze)
    res.pop("t0_ns", None), res.pop("t1_ns", None)
    print(f"ring ({'raw' if args.raw else 'typed'}, {args.groups}{', lean' if args.lean else ''}"
          f"{', +recorder' if args.recorder else ''}{', cpus ' + args.cpus if args.cpus else ''}): {res}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
