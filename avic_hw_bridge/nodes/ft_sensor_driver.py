"""ft_sensor_driver: raw F/T samples -> /wrench (bias removed, base frame, low-passed).

Backend `sim` reads /ft_sensor/raw (frame ft_sensor) from plant_sim. The sensor frame turns
with the last link, so each raw sample is paired with the /joint_states of the same stamp
for the tool angle. The processing is avic_control.ft_processing.WrenchProcessor, the
object the batch simulator runs. ~/tare (std_srvs/Trigger) takes the mean of the last
`tare_samples` raw samples as the bias; ~/reset_tare clears it. Saturation and dropouts go
to /diagnostics.

Backend `netft` streams from an ATI Net F/T (avic_hw_bridge.ati_netft.NetFtClient, RDT over
UDP). The sensor runs on its own clock, so each /joint_states (the servo bridge's step t_k)
takes the newest record not older than `max_sample_age_s`, and the /wrench is stamped t_k:
every message of a step keeps the step's stamp. No fresh record, or a latched fault (a
dropout longer than `fault_after_s`, a non-zero sensor status), means no /wrench for that
step (the controller then holds and the servo bridge's watchdog stops the arm); the
fault goes to /diagnostics and stays until ~/reset (std_srvs/Trigger) finds the stream
healthy again. Dropouts re-request the stream with exponential back-off.
"""
from __future__ import annotations

import sys
from collections import OrderedDict, deque

import numpy as np
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avic_control.build import build_processor
from avic_control.ros.lockstep import NEW, REPEAT
from avic_control.ros.messages import to_ns, wrench_array, wrench_stamped
from avic_control.ros.node import AvicNode
from avic_control.ros.runtime import ParamSpec, run
from avic_control.topics import PUBLISH_DEPTH, seconds
from avic_hw_bridge.ati_netft import NetFtClient

BACKENDS = ("sim", "netft")

SPECS = [
    ParamSpec("backend", str, "sim", "where samples come from: sim (/ft_sensor/raw) or netft (ATI Net F/T, UDP)",
              choices=BACKENDS, read_only=True),
    ParamSpec("tare_samples", int, 50, "raw samples averaged by ~/tare", range=(1, 100000)),
    ParamSpec("netft_host", str, "127.0.0.1", "netft: the sensor's IP address", read_only=True),
    ParamSpec("netft_port", int, 49152, "netft: the sensor's RDT UDP port", range=(1, 65535), read_only=True),
    ParamSpec("counts_per_force", float, 1e6, "netft: counts per N (sensor calibration, cfgcpf)",
              range=(1e-6, 1e12), read_only=True),
    ParamSpec("counts_per_torque", float, 1e6, "netft: counts per N m (sensor calibration, cfgcpt)",
              range=(1e-6, 1e12), read_only=True),
    ParamSpec("max_sample_age_s", float, 0.01, "netft: newest record older than this at a joint state: no /wrench",
              range=(1e-4, 10.0)),
    ParamSpec("dropout_timeout_s", float, 0.02, "netft: a silent stream is a dropout after this (re-request)",
              range=(1e-3, 10.0), read_only=True),
    ParamSpec("fault_after_s", float, 0.5, "netft: a dropout this long latches a fault", range=(1e-3, 60.0),
              read_only=True),
    ParamSpec("retry_initial_s", float, 0.05, "netft: first re-request delay, doubled up to retry_max_s",
              range=(1e-3, 10.0), read_only=True),
    ParamSpec("retry_max_s", float, 2.0, "netft: longest re-request delay", range=(1e-3, 60.0), read_only=True),
]
PENDING = 64  # stamps kept while waiting for the matching sample on the other topic


class FtSensorDriver(AvicNode):
    def __init__(self):
        super().__init__("ft_sensor_driver", SPECS)
        self.processor = build_processor(self.scenario)
        self.pub = self.create_publisher(WrenchStamped, "/wrench", PUBLISH_DEPTH)
        self.netft = None
        if self.params["backend"] == "sim":
            self.create_subscription(WrenchStamped, "/ft_sensor/raw", self.on_raw, 10)
        else:
            self.start_netft()
        self.create_subscription(JointState, "/joint_states", self.on_joints, 10)
        self.create_service(Trigger, "~/tare", self.on_tare)
        self.create_service(Trigger, "~/reset_tare", self.on_reset_tare)
        self.angles = OrderedDict()     # ns -> tool angle
        self.raws = OrderedDict()       # ns -> raw sample waiting for its joint state
        self.recent = deque(maxlen=self.params["tare_samples"])
        self.last_ns = -1
        self.last_msg = None
        self.flags = {"saturated": 0, "dropout": 0}

    def on_joints(self, msg: JointState) -> None:
        ns = to_ns(msg.header.stamp)
        # the netft backend steps on /joint_states (no raw topic): it answers a resent one
        if self.answered(ns, "/joint_states", republish=self.netft is not None):
            return
        self.angles[ns] = float(np.sum(msg.position))
        while len(self.angles) > PENDING:
            self.angles.popitem(last=False)
        if self.netft is not None:
            self.on_netft_step(ns)
        elif ns in self.raws:
            self.process(ns, self.raws.pop(ns))

    def on_raw(self, msg: WrenchStamped) -> None:
        ns = to_ns(msg.header.stamp)
        if self.answered(ns, "/ft_sensor/raw", republish=True):
            return
        raw = wrench_array(msg)
        if ns in self.angles:
            self.process(ns, raw)
        else:
            self.raws[ns] = raw
            while len(self.raws) > PENDING:
                self.raws.popitem(last=False)

    def answered(self, ns: int, topic: str, republish: bool) -> bool:
        """True if the message stamped ns is not a new step (AvicNode.stamp_verdict): a resent
        step is answered again from the cache if `republish`, any other is dropped."""
        verdict = self.stamp_verdict(topic, ns, self.last_ns)
        if verdict == REPEAT and republish and self.last_msg is not None:
            self.pub.publish(self.last_msg)
        return verdict != NEW

    def process(self, ns: int, raw: np.ndarray) -> None:
        self.recent.append(raw)
        w = self.processor.process(seconds(ns), raw, self.angles[ns])
        st = self.processor.status
        for flag in self.flags:
            if getattr(st, flag):
                self.flags[flag] += 1
                self.report("warn", f"F/T {flag}", {"stamp_ns": ns, **self.flags}, ns)
        self.last_ns = ns
        self.last_msg = wrench_stamped(ns, w)
        self.pub.publish(self.last_msg)
        self.done_at(ns)

    def on_tare(self, request, response):
        try:
            bias = self.processor.tare(np.array(self.recent))
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = "bias " + ", ".join(f"{b:.4f}" for b in bias)
        return response

    def on_reset_tare(self, request, response):
        self.processor.reset_tare()
        response.success, response.message = True, "bias cleared"
        return response


    # --- netft backend ------------------------------------------------------------------
    def start_netft(self) -> None:
        p = self.params
        self.netft = NetFtClient(p["netft_host"], p["netft_port"], counts_per_force=p["counts_per_force"],
                                 counts_per_torque=p["counts_per_torque"], dropout_timeout_s=p["dropout_timeout_s"],
                                 fault_after_s=p["fault_after_s"], retry_initial_s=p["retry_initial_s"],
                                 retry_max_s=p["retry_max_s"]).start()
        self.netft_state = "ok"
        self.netft_missing = 0
        self.create_service(Trigger, "~/reset", self.on_reset)
        self.create_timer(1.0, self.report_netft)

    def on_netft_step(self, ns: int) -> None:
        client = self.netft
        if client.fault is not None:
            self.netft_missing += 1
            self.set_netft_state("fault", f"F/T fault latched: {client.fault}", ns)
            return
        sample = client.latest(self.params["max_sample_age_s"])
        if sample is None:
            self.netft_missing += 1
            self.set_netft_state("dropout", "F/T dropout: no fresh RDT record", ns)
            return
        self.set_netft_state("ok", "F/T stream ok", ns)
        self.process(ns, sample.wrench)

    def set_netft_state(self, state: str, message: str, ns: int) -> None:
        if state != self.netft_state:
            self.netft_state = state
            level = {"ok": "ok", "dropout": "warn", "fault": "error"}[state]
            (self.get_logger().error if level == "error" else self.get_logger().info)(message)
            self.report(level, message, {"stamp_ns": ns, **self.netft_values()}, ns)

    def netft_values(self) -> dict:
        return {**self.netft.stats, "missing_steps": self.netft_missing, "fault": self.netft.fault or ""}

    def report_netft(self) -> None:
        level = {"ok": "ok", "dropout": "warn", "fault": "error"}[self.netft_state]
        self.report(level, f"netft {self.netft_state}", self.netft_values())

    def on_reset(self, request, response):
        response.success, response.message = self.netft.reset()
        if response.success:
            self.set_netft_state("ok", "F/T fault reset", self.last_ns)
        return response

    def destroy_node(self):
        if self.netft is not None:
            self.netft.close()
        super().destroy_node()


def main(args=None):
    return run(FtSensorDriver, args)


if __name__ == "__main__":
    sys.exit(main())
