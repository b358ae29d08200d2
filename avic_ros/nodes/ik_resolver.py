"""ik_resolver: /commanded_pose -> /joint_command by DLS (+ Yoshikawa null-space avoidance).

The resolver (avic_control.redundancy.IkResolver) is initialised from the /joint_states of
the first step and then integrates its own command (CLIK). It answers each pose with the
command stamped like that pose; q_cmd and its joint_rate (q_cmd - q_prev) / period go out as position
and velocity. It holds the last command - and reports on /diagnostics - on a non-finite
pose, on non-finite joint states, or when the newest joint state is older than `max_age_s`
relative to the pose.
"""
from __future__ import annotations

import math
import sys

import numpy as np
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from avic_control.build import IK_METHODS, build_ik
from avic_control.redundancy import joint_rate
from avic_ros.messages import float64_cdr, joint_state, to_ns
from avic_ros.node import AvicNode, StepReply
from avic_ros.runtime import ParamSpec, run
from avic_ros.topics import PUBLISH_DEPTH

SPECS = [
    ParamSpec("ik", str, "dls", "dls, or dls-sa (with singularity avoidance, eq. 11)", choices=IK_METHODS,
              read_only=True),
    ParamSpec("k1", float, -1.0, "eq. 11 null-space gain in [0, 1]; < 0: the scenario's", range=(-1.0, 1.0)),
    ParamSpec("max_age_s", float, 0.05, "hold when the newest joint state is older than this", range=(1e-4, 10.0)),
]


class IkResolverNode(AvicNode):
    NAME = "ik_resolver"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(on_change=self.on_change)
        self.ik = build_ik(self.scenario, self.params["ik"])
        if self.params["k1"] >= 0:
            self.ik.k1 = self.params["k1"]
        self.pub = self.publisher(JointState, "/joint_command", PUBLISH_DEPTH)
        self.pub_w = self.publisher(Float64, "~/manipulability", PUBLISH_DEPTH)
        self.subscription(JointState, "/joint_states", self.on_joints, 10)
        self.subscription(PoseStamped, "/commanded_pose", self.on_pose, 10)
        self.js = {}            # ns -> q, the first few steps (initialisation)
        self.js_ns = None       # newest joint-state stamp
        self.js_ok = True
        self.initialised = False
        self.pending = {}       # poses waiting for the joint state of their stamp (start-up only)
        self.reply = StepReply(self.pub, self.pub_w, later=self.after_answer)
        self.holding = False

    def on_change(self, changed: dict):
        if "k1" in changed and changed["k1"] >= 0:
            self.ik.k1 = float(changed["k1"])

    def on_joints(self, msg: JointState) -> None:
        ns = to_ns(msg.header.stamp)
        q = np.array(msg.position)
        self.js_ok = q.size == self.ik.arm.n and all(map(math.isfinite, msg.position))
        self.js_ns = ns if self.js_ns is None else max(ns, self.js_ns)
        if not self.initialised and self.js_ok:
            self.js[ns] = q
            if ns in self.pending:
                self.on_pose(self.pending.pop(ns))

    def on_pose(self, msg: PoseStamped) -> None:
        ns = to_ns(msg.header.stamp)
        if not self.new_step("/commanded_pose", ns, self.reply):
            return
        if not self.initialised:
            if ns not in self.js:
                self.pending[ns] = msg
                return
            self.ik.reset(self.js.pop(ns))
            self.initialised = True
            self.js.clear()
        x, y = msg.pose.position.x, msg.pose.position.y
        x_c = np.array([x, y])
        problem = None
        if not (math.isfinite(x) and math.isfinite(y)):
            problem = "non-finite commanded pose"
        elif not self.js_ok:
            problem = "non-finite or malformed joint state"
        elif self.js_ns is None or (ns - self.js_ns) * 1e-9 > self.params["max_age_s"]:
            problem = f"joint state older than max_age_s {self.params['max_age_s']:g} s"
        q_prev = self.ik.q.copy()
        if problem is None:
            q_cmd = self.ik.step(x_c).copy()
            if self.holding:
                self.report("ok", "resumed", {"stamp_ns": ns}, ns)
            self.holding = False
        else:
            q_cmd = q_prev
            if not self.holding:
                self.get_logger().warn(f"holding: {problem}")
                self.report("warn", f"hold: {problem}", {"stamp_ns": ns}, ns)
            self.holding = True
        self.reply.send(ns, (joint_state(ns, q_cmd, joint_rate(q_cmd, q_prev, self.ik.xi)),),
                        lambda: (float64_cdr(self.ik.arm.manipulability(q_cmd)),))
        self.done_at(self.run_ns(ns))


def main(args=None):
    return run(IkResolverNode, args)


if __name__ == "__main__":
    sys.exit(main())
