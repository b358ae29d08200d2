"""impedance_controller: classical PBIC or AVIC outer loop (avic_control.force_loop.ForceLoop).

/wrench (force ON the tool) -> /commanded_pose x_c, stamped like the wrench it answers, plus
the loop's state on /impedance_controller/{desired_wrench, force_error, psi, mode}, for
observers only, published as their CDR (avic_ros.messages' *_cdr builders). The desired force
comes from the scenario, the `desired_force_N` parameter or /desired_wrench.
Gains (M, B, gamma, K) and the desired force can be changed at run time; an invalid change -
e.g. a gamma outside the stability region of the implemented loop - is refused with the
reason, an accepted one is applied without a jump in x_c.
"""
from __future__ import annotations

import dataclasses
import sys

import numpy as np
from geometry_msgs.msg import PoseStamped, Vector3Stamped, WrenchStamped
from rclpy.parameter import Parameter
from std_msgs.msg import String

from avic_control.build import CONTROLLERS, build_controller
from avic_control.force_loop import ForceLoop
from avic_control.impedance import AdaptiveImpedance
from avic_control.stability import check_gamma
from avic_control.timebase import seconds
from avic_ros.messages import pose_stamped, string_cdr, to_ns, vector3_stamped_cdr, wrench_array, wrench_stamped_cdr
from avic_ros.node import AvicNode, StepReply
from avic_ros.runtime import ParameterError, ParamSpec, run
from avic_ros.topics import PUBLISH_DEPTH

ARRAY = Parameter.Type.DOUBLE_ARRAY


def _axes_or_empty(v):
    """empty (the scenario's value) or two finite values >= 0, one per axis (x, y)"""
    if v and (len(v) != 2 or not all(np.isfinite(v)) or min(v) < 0):
        return "needs two finite values >= 0 (x, y) or [] for the scenario's"


SPECS = [
    ParamSpec("controller", str, "avic", "outer loop", choices=CONTROLLERS, read_only=True),
    ParamSpec("desired_force_N", float, 0.0, "force to exert along the surface normal (N); 0: the scenario's",
              range=(0.0, 1000.0)),
    ParamSpec("M", ARRAY, [], "impedance mass per axis (kg)", validator=_axes_or_empty),
    ParamSpec("B", ARRAY, [], "impedance damping per axis (N s/m)", validator=_axes_or_empty),
    ParamSpec("gamma", ARRAY, [], "AVIC update rate per axis (eq. 35)", validator=_axes_or_empty),
    ParamSpec("K", ARRAY, [], "classical stiffness per axis (N/m); AVIC: free-space K", validator=_axes_or_empty),
    ParamSpec("max_age_s", float, 0.05, "hold position on a wrench older than this", range=(1e-4, 10.0)),
    ParamSpec("force_limit_N", float, 300.0, "retract above this contact force", range=(1.0, 5000.0)),
    ParamSpec("retract_m", float, 0.005, "retract distance against the normal", range=(0.0, 0.1)),
]
GAIN_KEYS = {"avic": {"M": "M", "B": "B", "gamma": "gamma", "K": "K_free"},
             "classical": {"M": "M", "B": "B", "K": "K"}}
"""Per controller: gain parameter -> its key in the scenario's section of that controller."""


class ImpedanceController(AvicNode):
    NAME = "impedance_controller"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(on_change=self.on_change)
        p = self.params
        self.kind = p["controller"]
        # The gain parameters in place of the scenario's (the one AvicNode loaded), checked by the controller.
        names = [name for name in GAIN_KEYS[self.kind] if p[name]]
        section = {**getattr(self.scenario, self.kind),
                   **{GAIN_KEYS[self.kind][name]: np.asarray(p[name], float) for name in names}}
        self.scenario = dataclasses.replace(self.scenario, **{self.kind: section})
        try:
            controller = build_controller(self.scenario, self.kind)
        except ValueError as exc:  # e.g. M or B not > 0
            raise ParameterError(", ".join(names), [p[name] for name in names], str(exc)) from None
        if self.kind == "avic":
            try:
                check_gamma(self.scenario, self.scenario.avic["gamma"])
            except ValueError as exc:  # an unstable gamma: the message gives both numbers
                raise ParameterError("gamma", p["gamma"] or self.scenario.avic["gamma"].tolist(), str(exc)) from None
        self.loop = ForceLoop(controller, p["max_age_s"], p["force_limit_N"], p["retract_m"])
        if p["desired_force_N"] > 0:
            self.loop.set_desired(self.loop.task.desired_wrench(p["desired_force_N"]))
        self.pub_pose = self.publisher(PoseStamped, "/commanded_pose", PUBLISH_DEPTH)
        self.pub_fd = self.publisher(WrenchStamped, "~/desired_wrench", PUBLISH_DEPTH)
        self.pub_err = self.publisher(Vector3Stamped, "~/force_error", PUBLISH_DEPTH)
        self.pub_psi = self.publisher(Vector3Stamped, "~/psi", PUBLISH_DEPTH)
        self.pub_mode = self.publisher(String, "~/mode", PUBLISH_DEPTH)
        self.subscription(WrenchStamped, "/wrench", self.on_wrench, 10)
        self.subscription(WrenchStamped, "/desired_wrench", self.on_desired, 10)
        self.ns0 = None
        self.reply = StepReply(self.pub_pose, self.pub_fd, self.pub_err, self.pub_psi, self.pub_mode,
                               later=self.after_answer)
        self.mode = None

    def on_wrench(self, msg: WrenchStamped) -> None:
        ns = to_ns(msg.header.stamp)
        now = self.now_ns()
        if not self.new_step("/wrench", ns, self.reply, now):
            return
        if self.ns0 is None:
            self.ns0 = ns
        out = self.loop.step(seconds(ns - self.ns0), wrench_array(msg), seconds(now - self.ns0))
        if out.mode != self.mode and out.mode in ("hold", "retract"):
            self.get_logger().warn(f"{out.mode}: {out.reason}")
            self.report("warn" if out.mode == "hold" else "error", f"{out.mode}: {out.reason}",
                        {"stamp_ns": ns, "mode": out.mode}, ns)
        elif out.mode != self.mode and self.mode in ("hold", "retract"):
            self.report("ok", f"resumed ({out.mode})", {"stamp_ns": ns}, ns)
        self.mode = out.mode
        self.reply.send(ns, (pose_stamped(ns, out.x_c),),
                        lambda: (wrench_stamped_cdr(ns, [*out.f_d, 0, 0, 0, 0]), vector3_stamped_cdr(ns, out.force_error),
                                 vector3_stamped_cdr(ns, out.psi), string_cdr(out.mode)))
        self.done_at(self.run_ns(ns))

    def on_desired(self, msg: WrenchStamped) -> None:
        try:
            self.loop.set_desired(wrench_array(msg)[:2])
        except ValueError as exc:
            self.get_logger().warn(f"/desired_wrench refused: {exc}")

    def on_change(self, changed: dict):
        """Runtime parameter changes: validated here, applied bumplessly."""
        ctrl = self.loop.controller
        gains = {k: np.asarray(v, float) for k, v in changed.items() if k in ("M", "B", "gamma", "K") and v}
        if isinstance(ctrl, AdaptiveImpedance) and gains.keys() & {"M", "B", "gamma"}:
            avic = {**self.scenario.avic, **{k: v for k, v in gains.items() if k in ("M", "B")}}
            scenario = dataclasses.replace(self.scenario, avic=avic)
            check_gamma(scenario, gains.get("gamma", ctrl.gamma))  # ValueError -> refused, both numbers
            self.scenario = scenario
        elif "gamma" in gains:
            return "gamma applies to the avic controller only"
        if isinstance(ctrl, AdaptiveImpedance):
            ctrl.set_gains(M=gains.get("M"), B=gains.get("B"), K_free=gains.get("K"), gamma=gains.get("gamma"))
        elif gains:
            ctrl.set_gains(self.loop.t, self.loop.f_d,
                           M=gains.get("M"), B=gains.get("B"), K=gains.get("K"))
        if changed.get("desired_force_N"):
            self.loop.set_desired(self.loop.task.desired_wrench(changed["desired_force_N"]))
        for key, attr in (("max_age_s", "max_age_s"), ("force_limit_N", "force_limit_N"), ("retract_m", "retract_m")):
            if key in changed:
                setattr(self.loop, attr, float(changed[key]))
        return None


def main(args=None):
    return run(ImpedanceController, args)


if __name__ == "__main__":
    sys.exit(main())
