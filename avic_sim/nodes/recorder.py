"""recorder: every topic of the graph, serialized as received, into one MCAP file per run.

Subscriptions are raw (no deserialisation, no re-encoding); each message is written with
log_time on the run's clock (its stamp: avic_sim.recording.run_clock) and publish_time its
receive time (wall clock, ns: the EventsExecutor of this rclpy cannot call back with the message
info that would carry the source timestamp). Via
avic_sim.recording.writer.McapRunWriter (profile ros2, ros2msg schemas, cdr, offered_qos_profiles,
small chunks flushed at least every 100 ms). The `avic_run` metadata record holds the
scenario, package version, git commit, start time and stop_after_s (the run's end, for a file
that is never closed); at the end an `avic_run_end` record adds every node's parameters, the
per-topic message counts and the steps each topic missed (avic_sim.recording.steps): on sim
time, the run's steps (duration / period) minus those received; on the wall clock
(servo_bridge timing free-run, whose loop skips cycles it cannot hold) the steps the owner
published that the topic lacks, /joint_states also against the `published` counter of
servo_bridge's last /diagnostics (steps_of_run "published"). A failed run (its owner's /run_end
at level error) counts up to the stamp of that /run_end only (run_end_ns), the answer topics up to
the last step the chain answered (avic_sim.recording.steps.failed_end); so does a run stopped
before its end (SIGINT, SIGTERM: `run_stopped` names the signal), up to the last step every
stamped topic holds. A stamp that is no step of the run (stray: off the grid, past the run's
last step, on one answer topic alone) is recorded, as it came, but counts as no step received;
the recorder names the stray stamps in one line.
SIGINT/SIGTERM close the file cleanly with its summary. /markers (the arm, the surface, x_c and
the force, avic_sim.markers.StepMarkers as the live view draws them) are written at
`markers_hz` of the steps' stamps, so that Foxglove's 3D panel shows the arm of a recording
(composed: made by the writing process from the step messages it writes, `RecordedMarkers` as
PipedRunWriter's `derive`: a frame is ~0.5 ms of Python the chain's process does not spend).

Composed in control_chain (`--node recorder`, last: run_sim.sh and run_hw.sh --composed), it
records the chain's own messages with no DDS at all: the chain's bus hands it each message
object its nodes publish (avic_ros.intra_process's tap) into a bounded queue, so the publisher
never waits (avic_sim.recording.feed.MessageFeed); they are encoded in the chain's observers'
slot, once the cycle's command is out (the bus's flush: MessageFeed.pump; servo_bridge in
free-run: in the wait for the drives' answer), by the thread that is there anyway, and by a thread
of the feed's own only when no slot comes (the start, the end, a backlog), and a
process of its own writes the file (avic_sim.recording.piped.PipedRunWriter: the CDR bytes over a
pipe that is never waited for, so the MCAP writing holds no lock of the chain's interpreter). A
message that the full queue or the pipe's full buffer could not take is counted, per topic, as
avic_run_end `queue_overflow`, and its steps as missing. Publish time: the wall clock of the
publish. Its chunks close every COMPOSED_FLUSH_NS of log or wall time, and the
writing process outlives a SIGKILL of the chain long enough to write all it was handed, so a
kill loses at most what the queue held and what was not yet handed to the pipe (the queue's
last DRAIN_S and the writer's SEND_S, under 100 ms of the run, as long as the thread keeps up:
the closing line says how far behind the publishes it wrote); in a
lockstep run, which has no deadline, `lockstep_queue` makes the chain wait for it instead. In
free-run `fifo_priority` keeps the feed's thread and the writing process from being preempted by
the machine's other work. It is open before the chain's first step (nothing waits for /recorder/ready),
ends with the run's /run_end as the chain's other nodes do, and closes the file when the chain
releases its nodes, with every node's parameters read in the process. Messages of other
processes are not in it.

A recording that cannot go on (the output cannot be opened: exit 2 as an invalid `output`; a
write that fails mid-run, e.g. a full disk) stops the run: /run_fault names the cause and the
run's owner ends the run (servo_bridge quick-stops the drives); the part written stays on disk
for `avic recover`.

Readiness (in a process of its own): the recorder publishes true on /recorder/ready (transient local) once every topic
of `require` has delivered a message (`ready_on: received`; plant_sim holds and resends step 0
until then, so no later step can be lost to a match the plant cannot see), or has a matched
publisher (`matched`: for servo_bridge, which waits before its first SYNC; the publishers'
side of a match can lag, so a few first steps may be lost - and are counted).
"""
from __future__ import annotations

import errno
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.clock import Clock, ClockType
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Bool

from avic_control.realtime import schedule_fifo
from avic_control.scene import Scene
from avic_ros.messages import cdr, marker_array_cdr, message_class, to_ns
from avic_ros.node import LATCHED, AvicNode
from avic_ros.runtime import ParameterError, ParamSpec, run, stop_signal
from avic_ros.topics import MARKERS, MARKERS_TYPE, OPTIONAL_TOPICS, PUBLISH_DEPTH, RUN_END, TOPICS, stamp_ns
from avic_sim.markers import MARKER_TOPICS, StepMarkers
from avic_sim.recording.feed import MessageFeed
from avic_sim.recording.run_clock import RunClock
from avic_sim.recording.metadata import QUEUE_OVERFLOW, RUN_STOPPED, metadata_json, run_metadata, scenario_from_metadata
from avic_sim.recording.piped import PipedRunWriter
from avic_sim.recording.schemas import qos_yaml
from avic_sim.recording.steps import (RECORDED_STRAY, RUN_END_NS, SIM_OWNER_TOPICS, recorded_steps_missing,
                                     recorded_stray, stray_note)
from avic_sim.recording.writer import FLUSH_PERIOD_NS, McapRunWriter

GRAPH_TOPICS = {**TOPICS, **OPTIONAL_TOPICS}  # docs/topics.md
# Topics carrying one message per control step: the run is complete when the last step's arrived.
STEP_TOPICS = ("/wrench", "/commanded_pose", "/joint_command")
# Every stamped per-step topic (the stamp is the control step's): drops are counted on these as
# the steps of the run that the file does not hold (a resent step counts once).
STAMPED_TOPICS = ("/clock", "/joint_states", "/ft_sensor/raw", "/wrench", "/commanded_pose",
                  "/impedance_controller/desired_wrench", "/impedance_controller/force_error",
                  "/impedance_controller/psi", "/joint_command")
PARAMETERS_TIMEOUT_S = 5.0
NODES = ("plant_sim", "servo_bridge", "ft_sensor_driver", "impedance_controller", "ik_resolver")
COMPOSED_FLUSH_NS = FLUSH_PERIOD_NS // 2   # composed: the open chunk's span at most (log and wall time)

SPECS = [
    ParamSpec("output", str, "", "MCAP file to write; empty: runs/<UTC time>/run.mcap", read_only=True),
    ParamSpec("controller", str, "", "recorded in the metadata (what run_sim.sh started)", read_only=True),
    ParamSpec("ik", str, "", "recorded in the metadata", read_only=True),
    ParamSpec("idle_timeout_s", float, 5.0, "close the file when no message came for this long (wall s) "
              "between the run's first step and its last", range=(0.1, 3600.0), read_only=True),
    ParamSpec("markers_hz", float, 50.0, "/markers (the arm, for Foxglove's 3D panel) written at this rate of "
              "the steps' stamps; 0: none", range=(0.0, 1e6), read_only=True),
    ParamSpec("lockstep_queue", int, 0, "composed in a lockstep run (no deadline to miss): the chain's node that "
              "publishes waits while this many messages wait for the file, which bounds what a kill of the chain "
              "loses (0: never wait, as a free-run cycle must not)", range=(0, 1_000_000), read_only=True),
    ParamSpec("fifo_priority", int, 0, "composed in free-run: SCHED_FIFO priority of the recording's thread and "
              "its writing process, below "
              "every real-time thread of the run (servo_bridge's cycle, the emulated drives); 0: SCHED_OTHER",
              range=(0, 99), read_only=True),
    ParamSpec("ready_on", str, "received", "ready once every `require` topic delivered a message (received) "
              "or has a matched publisher (matched)", choices=("received", "matched"), read_only=True),
    ParamSpec("require", Parameter.Type.STRING_ARRAY, list(TOPICS),
              "ready (/recorder/ready) once each of these topics has a matched publisher", read_only=True,
              validator=lambda items: next((f"{t!r} is not a recorded topic" for t in items
                                            if t not in {**TOPICS, **OPTIONAL_TOPICS}), None)),
]


class Recorder(AvicNode):
    NAME = "recorder"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(reports_faults=True)
        self.composed = self.delivery.local    # in control_chain: fed by the chain's bus
        out = self.params["output"] or f"runs/{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}/run.mcap"
        self.path = Path(out)
        metadata = run_metadata(self.scenario, self.params["controller"], self.params["ik"], source="ros",
                                stop_after_s=self.params["stop_after_s"])
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.composed:   # written by a process of its own, fed over a pipe; /markers made there
                derive = RecordedMarkers.spec(self.scenario, self.params["markers_hz"]) if self.params["markers_hz"] > 0 else None
                self.writer = PipedRunWriter(self.path, metadata, flush_period_ns=COMPOSED_FLUSH_NS,
                                             flush_wall_s=COMPOSED_FLUSH_NS / 1e9,
                                             fifo_priority=self.params["fifo_priority"], derive=derive)
            else:
                self.writer = McapRunWriter(self.path, metadata=metadata)
        except OSError as exc:
            raise ParameterError("output", out, f"cannot be written: {exc.strerror or exc}") from None
        self.write_failed = ""         # why the file could not be written on, once it could not
        qos = QoSProfile(depth=PUBLISH_DEPTH, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.VOLATILE, history=QoSHistoryPolicy.KEEP_LAST)
        self.last_stamp = {t: -1 for t in STEP_TOPICS}
        self.stamps = {t: set() for t in STAMPED_TOPICS if t in self.params["require"]}
        self.subs = {}
        self.received = set()
        self._topics_ok_at = None
        self.markers = None
        if self.params["markers_hz"] > 0 and not self.composed:
            self.markers = RecordedMarkers(self.scenario, self.params["markers_hz"])
            for channel in RecordedMarkers.channels:
                self.writer.add_channel(*channel)
        self.on_topic = {}             # topic -> its callback
        self.clock = RunClock(GRAPH_TOPICS)
        for topic, type_name in GRAPH_TOPICS.items():
            self.writer.add_channel(topic, type_name, qos_yaml(depth=PUBLISH_DEPTH))
            self.on_topic[topic] = self._callback(topic)
            if not self.composed:
                self.subs[topic] = self.subscription(message_class(type_name), topic,
                                                     lambda data, on=self.on_topic[topic]: self.take(on, data),
                                                     qos, raw=True)
        self.run_failed = ""           # the reason on /run_end, if the run's owner said it failed
        self.run_end_ns = None         # the stamp of the first /run_end (the owner's clock)
        self.published = None          # (servo_bridge's `published` counter, its stamp), last /diagnostics
        self.node_params: dict = {}    # {node: {parameter: value}}
        self._param_clients: dict = {}        # {node: (list_parameters, get_parameters) clients}
        self._asked: set = set()
        self._started = time.monotonic()
        self.ready_sent = False
        self.last_rx = None            # monotonic time of the newest message, from the first step after ready
        self.feed = None
        if self.composed:
            self.feed = MessageFeed(GRAPH_TOPICS, lambda topic, msg: cdr(msg),
                                    lambda topic, data, ns: self.on_topic[topic](data, ns),
                                    self.writer.flush_if_due, self.on_write_error,
                                    hold_at=self.params["lockstep_queue"] or None, wake_on=(STEP_TOPICS[-1],),
                                    on_start=self.prepare_feed_thread)
            self.delivery.bus.attach_tap(self.feed)
            self.feed.start()
            self.get_logger().info(f"recording {self.path} by process {self.writer.pid}")
            return
        self.pub_ready = self.publisher(Bool, "/recorder/ready", LATCHED)
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.05, self.flush_if_due, clock=wall)
        self.ready_timer = self.create_timer(0.02, self.check_ready, clock=wall)
        self.create_timer(0.5, self.check_idle, clock=wall)

    def _callback(self, topic: str):
        step_topic = topic in self.last_stamp
        stamps = self.stamps.get(topic)
        diagnostics = topic == "/diagnostics"
        run_end = topic == RUN_END
        markers = self.markers

        composed = self.composed
        clock = self.clock

        def on_message(data: bytes, now: int) -> bool:
            """data (CDR) on topic at now (wall clock, ns): logged on the run's clock, published at
            now (RunClock); False if the writer did not take it (the step is then missing); OSError
            if the file cannot be written."""
            if not self.writer.write_serialized(topic, data, clock.log_time(topic, data), now):
                return False
            self.received.add(topic)
            for derived, frame, frame_ns in markers.derive(topic, data) if markers is not None else ():
                self.writer.write_serialized(derived, frame, frame_ns, now)
            if diagnostics and b"servo_bridge" in data:
                self.note_published(data)
            if run_end and self.run_end_ns is None:
                self.run_end_ns = stamp_ns(data)
            if self.last_rx is not None or (step_topic and self.ready_sent):
                self.last_rx = time.monotonic()   # the idle clock runs from the run's first step
            if stamps is not None:
                ns = stamp_ns(data)
                stamps.add(ns)
                if step_topic and not composed:   # composed: the run ends with the chain's /run_end
                    self.last_stamp[topic] = max(self.last_stamp[topic], self.run_ns(ns))
                    if self.stop_ns is not None and min(self.last_stamp.values()) >= self.stop_ns:
                        self.done_at(self.stop_ns)
            return True

        return on_message

    def prepare_feed_thread(self) -> None:
        """Composed, on the recording's thread: SCHED_FIFO at `fifo_priority` if asked (and allowed)."""
        if self.params["fifo_priority"] > 0:
            self.get_logger().info(f"recording thread: {schedule_fifo(self.params['fifo_priority'])}")

    def take(self, on_message, data: bytes) -> None:
        """A message received over DDS, now: on_message(data, now) unless the file failed."""
        if self.write_failed:
            return
        try:
            on_message(data, time.time_ns())
        except OSError as exc:
            self.on_write_error(exc)

    def flush_if_due(self) -> None:
        if self.write_failed:
            return
        try:
            self.writer.flush_if_due()
        except OSError as exc:
            self.on_write_error(exc)

    def on_write_error(self, exc: OSError) -> None:
        """The file cannot be written on (composed: on the feed's thread): no more writes, and the
        run stops, its owner told on /run_fault (servo_bridge quick-stops the drives)."""
        if self.write_failed:
            return
        reason = errno.errorcode.get(exc.errno, "") if exc.errno else ""
        self.write_failed = f"cannot write {self.path}: {exc.strerror or exc}{f' ({reason})' if reason else ''}"
        self.get_logger().error(f"{self.write_failed}; stopping the run (the part written: avic recover)")
        self.report_fault(self.write_failed)

    def note_published(self, data: bytes) -> None:
        """Keep servo_bridge's `published` counter (the /joint_states it sent) and the stamp of
        the /diagnostics that carries it, for the /joint_states missed in a wall-clock run: the
        last one stamped at or before the run's /run_end, once that has come."""
        msg = deserialize_message(data, DiagnosticArray)
        at = to_ns(msg.header.stamp)
        if self.run_end_ns is not None and at > self.run_end_ns:
            return
        for status in msg.status:
            if status.hardware_id == "servo_bridge":
                value = next((kv.value for kv in status.values if kv.key == "published"), None)
                if value is not None and value.isdigit():
                    self.published = (int(value), at)

    def check_ready(self) -> None:
        """Ready once every `require` topic is received (or matched) and the parameters of every
        node up by then have arrived (asked now, not during the run: new service clients open
        transport connections, which can stall this process for a third of a second)."""
        if self.ready_sent:   # an event of the timer queued before its cancel() still calls back (EventsExecutor)
            return
        require = self.params["require"]
        if self.params["ready_on"] == "received":
            ok = all(t in self.received for t in require)
        else:
            ok = all(self.subs[t].get_publisher_count() >= 1 for t in require)
        if not ok:
            return
        self.ask_parameters()
        if self._topics_ok_at is None:
            self._topics_ok_at = time.monotonic()
        waiting = [name for name, values in self.node_params.items() if not values]
        if waiting and time.monotonic() - self._topics_ok_at < PARAMETERS_TIMEOUT_S:
            return
        if waiting:
            self.get_logger().warn(f"no parameters from {waiting} within {PARAMETERS_TIMEOUT_S:g} s")
        self.ready_sent = True
        self.ready_timer.cancel()
        self.pub_ready.publish(Bool(data=True))
        self.tell(f"{len(require)} topics {self.params['ready_on']}, parameters of "
                  f"{len(self.node_params)} nodes: ready to record (/recorder/ready)")

    def check_idle(self) -> None:
        """Nothing for idle_timeout_s after the run started: the publishers are gone or the
        transport lost this reader; close the file with what is missing rather than hang."""
        if self.last_rx is None or self.finished.done() or self.stop_ns is None:
            return
        idle = time.monotonic() - self.last_rx
        if idle > self.params["idle_timeout_s"] and self.done_at(self.stop_ns):
            self.get_logger().error(f"no message for {idle:.1f} s before the last step arrived on every topic "
                                    f"(newest stamps {self.last_stamp}): closing the file")

    def ask_parameters(self) -> None:
        """Ask every node of the graph that is up for all its parameters (for the metadata), once
        its parameter services are discovered."""
        for name in (set(self.get_node_names()) & set(NODES)) - set(self._param_clients):
            self._param_clients[name] = (self.create_client(ListParameters, f"/{name}/list_parameters"),
                                   self.create_client(GetParameters, f"/{name}/get_parameters"))
            self.node_params[name] = {}
        for name, (lister, getter) in self._param_clients.items():
            if name in self._asked or not (lister.service_is_ready() and getter.service_is_ready()):
                continue
            self._asked.add(name)

            def got_names(future, name=name, getter=getter):
                names = list(future.result().result.names)
                getter.call_async(GetParameters.Request(names=names)).add_done_callback(
                    lambda f: self.node_params[name].update(
                        {k: parameter_value_to_python(v) for k, v in zip(names, f.result().values)}))

            lister.call_async(ListParameters.Request()).add_done_callback(got_names)

    def composed_parameters(self) -> dict:
        """{node: {parameter: value}} of every node of the graph in this process (composed)."""
        return {node.get_name(): {name: parameter_value_to_python(p.get_parameter_value())
                                  for name, p in node.get_parameters_by_prefix("").items()}
                for node in self.executor.get_nodes() if node.get_name() in NODES}

    def close(self) -> None:
        if self.writer is None:
            return
        if self.feed is not None:
            self.feed.close()          # what is queued written, the thread ended
        if self.write_failed:
            self.writer.abandon()      # as it is on disk: `avic recover` makes it whole
            self.get_logger().error(f"{self.path} holds the run up to where writing failed ({self.write_failed}): "
                                    f"`avic recover` rewrites it complete")
            self.missing, self.total, self.stray, self.writer = {}, self.writer.message_count, {}, None
            return
        if self.composed and self.executor is not None:
            self.node_params = self.composed_parameters()
        stopped, last_ns = self.stopped_before_end()
        end_ns = self.run_end_ns if self.run_failed else last_ns   # a failed or stopped run counts up to its end
        missing, steps_of_run = recorded_steps_missing(self.stamps, self.node_params, self.scenario.period_ns,
                                                       self.steps, self.stop_ns, self.published, end_ns)
        stray = recorded_stray(self.stamps, self.node_params, self.scenario.period_ns, self.steps, end_ns)
        if stopped and last_ns is None:     # no step was due
            missing = dict.fromkeys(missing, 0)
        end = run_metadata_end(self.node_params, self.writer.counts(), missing, time.monotonic() - self._started,
                               self.run_failed, steps_of_run, end_ns)
        if stopped:
            end[RUN_STOPPED] = stopped
        if self.feed is not None:
            end[QUEUE_OVERFLOW] = json.dumps(self.feed.overflow, sort_keys=True)
        try:
            counts = self.writer.close(end)
        except OSError as exc:
            self.on_write_error(exc)
            self.writer.abandon()
            self.writer = None
            return
        behind = "" if self.feed is None else f" (written at most {self.feed.max_lag_ns / 1e6:.0f} ms after their publish)"
        self.get_logger().info(f"wrote {self.path}: {sum(counts.values())} messages{behind}; steps missing {missing}")
        if self.feed is not None and self.feed.overflow:
            self.get_logger().warn(f"{self.path}: the recording's queue was full: {sum(self.feed.overflow.values())} "
                                   f"messages not recorded {self.feed.overflow}")
        lost = ", ".join(f"{topic} {n}" for topic, n in missing.items() if n)
        said = f"steps missing: {lost}" if lost else "no step missing"
        if stopped and last_ns is None:
            said = f"the run stopped before its first step ({stopped})"
        elif stopped:
            of = "" if self.stop_ns is None else f" of {self.stop_ns / 1e9:.3f} s"
            at = (last_ns - min(min(s) for s in self._owned())) / 1e9
            said = f"the run stopped at {at:.3f} s{of} ({stopped}): {said} up to there"
        self.tell(f"recording closed: {self.path}, {sum(counts.values())} messages, {said}")
        if stray:
            self.get_logger().warn(f"{self.path}: {stray_note(stray, RECORDED_STRAY)}")
        self.missing, self.total = missing, sum(counts.values())
        self.stray = {topic: len(s) for topic, s in stray.items()}
        self.writer = None

    def _owned(self) -> list[set]:
        """The stamps received on the owner's topics (steps.SIM_OWNER_TOPICS), those that have any."""
        return [s for topic, s in self.stamps.items() if topic in SIM_OWNER_TOPICS and s]

    def stopped_before_end(self) -> tuple[str, int | None]:
        """Whether the file closes before the run's end with no failure said (runtime.stop_signal:
        a Ctrl-C, a SIGTERM), and the run's last step then: ("SIGINT", the stamp of the last step
        every stamped topic has received, the steps after it cut short in the chain; None before
        the first step), or ("", None) for a run that ended, failed or was not stopped."""
        signal_name = stop_signal()
        if signal_name is None or self.finished.done() or self.run_failed or self.write_failed:
            return "", None
        owned = self._owned()
        if not owned:
            return signal_name, None
        if self.stop_ns is not None and max(max(s) for s in owned) - min(min(s) for s in owned) >= self.stop_ns:
            return "", None       # stopped in its linger: the run had its last step
        return signal_name, min(max(s) for s in self.stamps.values() if s)

    def on_run_complete(self) -> None:
        """In a process of its own the recorder ends once it holds every topic's last step (done_at)
        or after idle_timeout_s, not on /run_end: steps still queued for it when the owner ends are
        recorded too. Composed, it ends as the chain's other nodes (the file closes at release)."""
        if self.composed:
            super().on_run_complete()

    def on_run_failed(self, reason: str) -> None:
        self.run_failed = reason  # into avic_run_end; the file is closed next (on_finish)

    def on_finish(self) -> None:
        if self.composed:      # the chain's nodes still publish until the container releases them
            return
        self.close()
        dropped = {t: m for t, m in self.missing.items() if m}
        self.report("warn" if dropped else "ok", f"steps missing {dropped}" if dropped else "no step missing",
                    {"steps_missing": self.missing, "messages": self.total, "stray_messages": self.stray})

    def release(self) -> None:
        self.close()  # SIGINT/SIGTERM too: the file gets its summary


class RecordedMarkers:
    """The recorder's /markers: a MarkerArray after the message that completes a due step, logged
    at that step's stamp. Composed, made in the writing process (PipedRunWriter's derive, `spec`)."""

    channels = ((MARKERS, MARKERS_TYPE, qos_yaml(depth=PUBLISH_DEPTH)),)

    def __init__(self, scenario, markers_hz: float):
        self.markers = StepMarkers(Scene.from_scenario(scenario), markers_hz)

    @classmethod
    def spec(cls, scenario, markers_hz: float) -> dict:
        """The derive spec that makes them for this scenario at markers_hz (`recorded_markers`)."""
        return {"factory": f"{__name__}:recorded_markers",
                "args": {"scenario_raw": metadata_json(scenario.raw), "scenario": scenario.name, "markers_hz": markers_hz}}

    def derive(self, topic: str, data: bytes) -> tuple[tuple[str, bytes, int], ...]:
        scene = self.markers.offer(topic, data) if topic in MARKER_TOPICS else None
        return () if scene is None else ((MARKERS, marker_array_cdr(*scene), scene[0]),)


def recorded_markers(scenario_raw: str, scenario: str, markers_hz: float) -> RecordedMarkers:
    """RecordedMarkers in the writing process, the scenario rebuilt from RecordedMarkers.spec's args."""
    sc = scenario_from_metadata({"scenario_raw": json.loads(scenario_raw), "scenario": scenario})
    return RecordedMarkers(sc, markers_hz)


def run_metadata_end(node_params: dict, counts: dict, missing: dict, wall_s: float, run_failed: str,
                     steps_of_run: str = "", run_end_ns: int | None = None) -> dict:
    """The avic_run_end record; steps_of_run only for a wall-clock run (what steps_missing counts
    against, avic_sim.recording.steps.PUBLISHED); run_end_ns (RUN_END_NS) only for a failed run
    whose /run_end came, the stamp steps_missing counts up to."""
    end = {"nodes": json.dumps(node_params, sort_keys=True, default=str),
           "message_counts": json.dumps(counts, sort_keys=True),
           "steps_missing": json.dumps(missing, sort_keys=True), "wall_time_s": repr(wall_s),
           "run_failed": run_failed}
    if steps_of_run:
        end["steps_of_run"] = steps_of_run
    if run_end_ns is not None:
        end[RUN_END_NS] = str(run_end_ns)
    return end


def main(args=None):
    return run(Recorder, args)


if __name__ == "__main__":
    sys.exit(main())
