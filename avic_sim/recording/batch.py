"""A batch RunLog into an MCAP recording, as the ROS graph would have published it
(write_run_mcap: every topic of the contract, each step's messages encoded as whole columns
through the fixed CDR layouts), and stamps_ns (times to exact ns stamps), which the reader
side shares."""
from __future__ import annotations

import struct
from datetime import datetime, timedelta, timezone

import numpy as np

from avic_control.redundancy import joint_rate
from avic_control.scenario import build_arm
from avic_ros.topics import BASE_FRAME, FRAMES, TOPICS, joint_names
from avic_sim.recording.cdr_layout import layout_clock, layout_float64, layout_joint_state, layout_stamped
from avic_sim.recording.metadata import metadata_json, run_metadata
from avic_sim.recording.writer import McapRunWriter


def stamps_ns(t) -> np.ndarray:
    """Integer ns stamps of a run's times t = seconds(stamp_ns); checked to round-trip exactly."""
    t = np.asarray(t, dtype=float)
    ns = np.rint(t * 1e9).astype(np.int64)
    if not np.array_equal(ns / 1e9, t):
        raise ValueError("run times are not whole nanoseconds (t = stamp_ns / 1e9)")
    return ns


def _string_payload(value: str) -> bytes:
    data = value.encode() + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(data)) + data


def _sec_nsec(ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (ns // 1_000_000_000).astype(np.int32), (ns % 1_000_000_000).astype(np.uint32)


def write_run_mcap(log, path, metadata: dict | None = None, block: int = 2000, **writer_options) -> dict[str, int]:
    """Write a batch RunLog as the ROS graph would have published it: every topic of TOPICS,
    stamped t_k, log and publish time t_k, frames as FRAMES. metadata: extra avic_run keys.
    Returns the message count per topic."""
    sc = log.scenario
    ns = stamps_ns(log.t)
    n_steps = len(ns)
    n_joints = log.q.shape[1]
    names = joint_names(n_joints)
    # The IK resolver's joint rate command, starting from the plant's q.
    q_prev = np.vstack([log.q[:1], log.q_cmd[:-1]])
    qd_cmd = joint_rate(log.q_cmd, q_prev, sc.period_s)
    _, w_cmd = build_arm(sc).tool_kinematics(log.q_cmd)
    started = datetime.now(timezone.utc) - timedelta(seconds=float(log.wall_time_s or 0.0))
    meta = run_metadata(sc, log.controller, log.ik, nodes={"avic_sim.simulator": {
        "scenario": sc.name, "controller": log.controller, "ik": log.ik,
        "duration_s": float(log.t[-1] - log.t[0]), "use_sim_time": True}},
        source="batch", start_time=started, wall_time_s=float(log.wall_time_s))
    meta.update({k: v if isinstance(v, str) else metadata_json(v) for k, v in (metadata or {}).items()})

    frame = {topic: FRAMES.get(topic, BASE_FRAME) for topic in TOPICS}
    lay_js = layout_joint_state(frame["/joint_states"], names, n_joints, n_joints, n_joints)
    lay_cmd = layout_joint_state(frame["/joint_command"], names, n_joints, n_joints, 0)
    lay_w = {t: layout_stamped("wrench", frame[t]) for t in
             ("/ft_sensor/raw", "/wrench", "/impedance_controller/desired_wrench")}
    lay_v = {t: layout_stamped("vector3", frame[t]) for t in
             ("/impedance_controller/force_error", "/impedance_controller/psi")}
    lay_pose = layout_stamped("pose", frame["/commanded_pose"])
    lay_clock, lay_f64 = layout_clock(), layout_float64()
    mode_bytes = {m: _string_payload(str(m)) for m in np.unique(np.asarray(log.mode, dtype=str))}

    def pad6(a2):
        out = np.zeros((len(a2), 6))
        out[:, :2] = a2
        return out

    def pad3(a2):
        out = np.zeros((len(a2), 3))
        out[:, :2] = a2
        return out

    options = {"flush_wall_s": None} | writer_options  # a batch file's layout is deterministic
    with McapRunWriter(path, metadata=meta, **options) as writer:
        for topic, type_name in TOPICS.items():
            writer.add_channel(topic, type_name)
        for a in range(0, n_steps, block):
            b = min(a + block, n_steps)
            n = b - a
            sec, nsec = _sec_nsec(ns[a:b])
            st = {"sec": sec, "nanosec": nsec}
            pose = np.zeros((n, 7))
            pose[:, :2] = log.x_c[a:b]
            pose[:, 6] = 1.0
            wrench = np.asarray(log.wrench[a:b], dtype=float)
            payloads = {
                "/clock": lay_clock.encode(n, **st),
                "/joint_states": lay_js.encode(n, **st, position=log.q[a:b], velocity=log.qd[a:b],
                                               effort=log.effort[a:b]),
                "/ft_sensor/raw": lay_w["/ft_sensor/raw"].encode(n, **st, w=log.raw_wrench[a:b]),
                "/wrench": lay_w["/wrench"].encode(n, **st, w=wrench),
                "/commanded_pose": lay_pose.encode(n, **st, p=pose),
                "/impedance_controller/desired_wrench":
                    lay_w["/impedance_controller/desired_wrench"].encode(n, **st, w=pad6(log.f_d[a:b])),
                "/impedance_controller/force_error":
                    lay_v["/impedance_controller/force_error"].encode(n, **st, v=pad3(-wrench[:, :2] - log.f_d[a:b])),
                "/impedance_controller/psi": lay_v["/impedance_controller/psi"].encode(n, **st, v=pad3(log.psi[a:b])),
                "/impedance_controller/mode": [mode_bytes[str(m)] for m in log.mode[a:b]],
                "/joint_command": lay_cmd.encode(n, **st, position=log.q_cmd[a:b], velocity=qd_cmd[a:b]),
                "/ik_resolver/manipulability": lay_f64.encode(n, data=w_cmd[a:b]),
            }
            columns = [payloads[topic] for topic in TOPICS]
            topics = list(TOPICS)
            write = writer.write_serialized
            for i in range(n):
                stamp = int(ns[a + i])
                for topic, col in zip(topics, columns):
                    write(topic, col[i], stamp, stamp)
        return writer.counts()
