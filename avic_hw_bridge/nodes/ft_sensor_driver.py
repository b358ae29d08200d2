"""ft_sensor_driver: raw F/T samples -> /wrench (bias removed, base frame, low-passed).

The raw samples come from the F/T source the `backend` parameter picks
(avic_hw_bridge.ft_sources.backends): `sim` reads /ft_sensor/raw (frame ft_sensor) from
plant_sim (ft_sources.sim); `netft` streams from an ATI Net F/T, RDT over UDP
(ft_sources.netft). The sensor frame turns with the last link, so each raw sample is paired
with the /joint_states of the same stamp for the tool angle, and the /wrench is stamped like
it: every message of a step keeps the step's stamp. The processing is
avic_control.ft_processing.WrenchProcessor, the object the batch simulator runs; it removes
the weight of the tool (the scenario's robot.tool: mass, centre of mass in ft_sensor) at each
sample's tool angle when sensor.gravity_compensation is true. ~/tare (std_srvs/Trigger) takes
the mean of the last `tare_samples` raw samples, each less the tool's weight at its own pose,
as the bias (out of contact), so a later pose does not bring the weight back; ~/reset_tare
clears it. Saturation and dropouts go to /diagnostics.

A source with its own stream (netft) steps on /joint_states: a step it has no fresh record
for, or one with a latched fault (a dropout longer than `fault_after_s`, a non-zero sensor
status), gets no /wrench (the controller then holds and the servo bridge's watchdog stops
the arm); the source's state changes go to /diagnostics, a latched fault stays until ~/reset
(std_srvs/Trigger) finds the stream healthy again, and the state is reported every second.
While active, a latched fault goes to the run's owner at once, once per fault (/run_fault,
`F/T fault latched: <cause>`): servo_bridge quick-stops the drives and fails the run naming
it, where it would otherwise wait for the step this node no longer answers.
While no step comes (before the first, or IDLE_S after the last, active or not) the source is
drained every IDLE_S: the first step of a run reads the records of one IDLE_S, not all those
queued since configure (bench/RESULTS.md, "Start-up stalls of a free-run run").

A managed node (avic_ros.lifecycle; /ft_sensor_driver/change_state, get_state):
configure opens the source (netft: the UDP socket, the RDT stream requested), activate starts
answering steps with /wrench, deactivate stops that (the source kept), cleanup closes the
source. `autostart` (default true) steps it to active when it starts.
"""
from __future__ import annotations

import sys
import time
from collections import OrderedDict, deque

import numpy as np
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avic_control.build import build_processor
from avic_control.robot_model import tool_angle
from avic_control.timebase import seconds
from avic_hw_bridge.ft_sources.backends import FT_SOURCES, open_ft_source
from avic_ros.lifecycle import AvicLifecycleNode
from avic_ros.messages import to_ns, wrench_array, wrench_stamped
from avic_ros.node import StepReply
from avic_ros.runtime import ParamSpec, run
from avic_ros.topics import PUBLISH_DEPTH

SPECS = [
    ParamSpec("backend", str, "sim", "where samples come from: sim (/ft_sensor/raw) or netft (ATI Net F/T, UDP)",
              choices=tuple(FT_SOURCES), read_only=True),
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
PENDING = 64  # joint-state stamps kept while waiting for the matching raw sample
IDLE_S = 0.02  # no step for this long: the source is drained (its records taken in) every IDLE_S


class FtSensorDriver(AvicLifecycleNode):
    NAME = "ft_sensor_driver"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(reports_faults=True)
        self.processor = build_processor(self.scenario)
        self.pub = self.publisher(WrenchStamped, "/wrench", PUBLISH_DEPTH)
        self.kind = FT_SOURCES[self.params["backend"]]
        self.source = None      # configure .. cleanup
        self.active = False
        if self.kind.raw_topic is not None:
            self.subscription(WrenchStamped, self.kind.raw_topic, self.on_raw, 10)
        if self.kind.latches_faults:
            self.create_service(Trigger, "~/reset", self.on_reset)
            self.create_timer(1.0, self.report_source)
        self._stepped_at = 0.0  # time.monotonic() of the last /joint_states while active
        if self.kind.raw_topic is None:   # a source that streams on its own queues records between steps
            self.create_timer(IDLE_S, self.drain_idle, clock=self.wall)
        self.subscription(JointState, "/joint_states", self.on_joints, 10)
        self.create_service(Trigger, "~/tare", self.on_tare)
        self.create_service(Trigger, "~/reset_tare", self.on_reset_tare)
        self.angles = OrderedDict()     # ns -> tool angle
        self.recent = deque(maxlen=self.params["tare_samples"])
        self.reply = StepReply(self.pub)
        self.flags = {"saturated": 0, "dropout": 0}
        self.told = None        # the latched source fault the run's owner has been told of
        self.autostart()

    # --- lifecycle (avic_ros.lifecycle) -------------------------------------
    def configure(self) -> None:
        self.source = open_ft_source(self.params["backend"], self.params)

    def activate(self) -> None:
        self.active = True

    def deactivate(self) -> None:
        self.active = False

    def cleanup(self) -> None:
        self.active = False
        if self.source is not None:
            self.source.close()
        self.source = None

    def on_joints(self, msg: JointState) -> None:
        if not self.active:
            return
        self._stepped_at = time.monotonic()
        ns = to_ns(msg.header.stamp)
        # a source with its own stream steps on /joint_states (no raw topic): it answers a resent one
        if not self.new_step("/joint_states", ns, self.reply, resend=self.kind.raw_topic is None):
            return
        self.angles[ns] = tool_angle(msg.position)
        while len(self.angles) > PENDING:
            self.angles.popitem(last=False)
        raw = self.source.sample(ns)
        self.report_source_events(ns)
        self.tell_fault(ns)
        if raw is not None:
            self.process(ns, raw)

    def on_raw(self, msg: WrenchStamped) -> None:
        if not self.active:
            return
        ns = to_ns(msg.header.stamp)
        if not self.new_step(self.kind.raw_topic, ns, self.reply):
            return
        raw = wrench_array(msg)
        if ns in self.angles:
            self.process(ns, raw)
        else:
            self.source.put(ns, raw)

    def process(self, ns: int, raw: np.ndarray) -> None:
        self.recent.append((raw, self.angles[ns]))
        w = self.processor.process(seconds(ns), raw, self.angles[ns])
        st = self.processor.status
        for flag in self.flags:
            if getattr(st, flag):
                self.flags[flag] += 1
                self.report("warn", f"F/T {flag}", {"stamp_ns": ns, **self.flags}, ns)
        self.reply.send(ns, (wrench_stamped(ns, w),))
        self.done_at(self.run_ns(ns))

    def on_tare(self, request, response):
        try:
            bias = self.processor.tare(np.array([raw for raw, _ in self.recent]).reshape(-1, 6),
                                       [phi for _, phi in self.recent])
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

    # --- the source's state -------------------------------------------------------------
    def drain_idle(self) -> None:
        if self.source is not None and time.monotonic() - self._stepped_at >= IDLE_S:
            self.source.drain()
            self.tell_fault()

    def tell_fault(self, ns: int | None = None) -> None:
        """While active, a fault the source latched goes to the run's owner (/run_fault), once;
        told again if it latches again after a ~/reset."""
        fault = self.source.fault()
        if fault is None:
            self.told = None
        elif fault != self.told and self.active:
            self.told = fault
            self.report_fault(f"F/T fault latched: {fault}", ns)

    def report_source_events(self, ns: int) -> None:
        for level, message, values in self.source.pop_events():
            (self.get_logger().error if level == "error" else self.get_logger().info)(message)
            self.report(level, message, {"stamp_ns": ns, **values}, ns)

    def report_source(self) -> None:
        if self.source is not None:
            self.report(*self.source.status())

    def on_reset(self, request, response):
        if self.source is None:
            response.success, response.message = False, "not configured"
            return response
        response.success, response.message = self.source.reset()
        self.report_source_events(self.reply.ns)
        return response


def main(args=None):
    return run(FtSensorDriver, args)


if __name__ == "__main__":
    sys.exit(main())
