"""What every avic node shares: the scenario parameter, stopping on its own, diagnostics."""
from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import Bool

from avic_control.scenario import load_scenario, parse_overrides, rate_override
from avic_ros.composition import composed, node_options
from avic_ros.delivery import DDS
from avic_ros.lockstep import AHEAD, CHAIN, NEW, REPEAT, STALE, StepAnswers, classify, drop_reason
from avic_ros.messages import diagnostics, to_ns
from avic_ros.pacer import PACER, Paced
from avic_ros.progress import PROGRESS_S, process_age_s, run_line
from avic_ros.rclpy_workarounds import adopt_clock_subscription, now_ns
from avic_ros.runtime import ParameterError, ParamSpec, declare_parameters
from avic_ros.topics import PUBLISH_DEPTH, RUN_END, RUN_FAULT, stamp_ns

LINGER_S = 0.5  # wall time a finished node stays up so its last messages are delivered
FAILED_LINGER_S = 0.1  # after a failed run's /run_end: for the messages still in flight
LATCHED = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
"""QoS of /recorder/ready: a subscriber that joins late still gets the last value."""


COMMON = [
    ParamSpec("scenario", str, "flat", "scenario name (config/scenarios) or YAML file", read_only=True),
    ParamSpec("rate_hz", float, 0.0, "control rate (Hz): the scenario's control_period_s becomes 1/rate_hz "
              "(a whole number of ns); 0: the scenario's", range=(0.0, 1e9), read_only=True),
    ParamSpec("set", Parameter.Type.STRING_ARRAY, [""], "scenario overrides KEY=VALUE, as `avic sim --set` "
              "(e.g. sensor.cutoff_hz=100.0); [\"\"]: none", read_only=True),
    ParamSpec("stop_after_s", float, 0.0, "stop after the step stamped at this time (s); 0: the scenario's "
              "duration_s, < 0: never; at most the scenario's longest meaningful run (max_duration_s)",
              range=(-1.0, 1e6)),
]

WAIT_READY = ParamSpec(
    "wait_ready", Parameter.Type.STRING_ARRAY, [""],
    "hold at step 0 until std_msgs/Bool true (transient local) on each of these topics, e.g. /recorder/ready "
    "(the recorder has received every topic); [\"\"]: none", read_only=True,
    validator=lambda items: next((f"{t!r} is not a topic" for t in items if t and not t.startswith("/")), None))
"""The parameter of the nodes that own the first step (plant_sim, servo_bridge); see watch_ready."""


class StepReply:
    """What a node published for the step it answered last, on which publishers: a resent step
    (lockstep REPEAT) is answered again with these very messages, never recomputed. `later`
    runs the building of the observers' messages (AvicNode.after_answer; default: at once)."""

    def __init__(self, *publishers, later=None):
        self.publishers = publishers
        self.later = later or (lambda work: work())
        self.ns = -1
        self.messages = ()

    def send(self, ns: int, messages, observed=None) -> None:
        """Answer the step stamped ns with `messages` (one per publisher, in order) and keep them;
        observed(): the messages of the publishers left, for observers only (each a message or
        its CDR, messages' *_cdr builders), built and published through `later`."""
        self.ns, self.messages = ns, tuple(messages)
        self.resend()
        if observed is not None:
            first = len(self.messages)
            self.later(lambda: self._observe(ns, first, tuple(observed())))

    def _observe(self, ns: int, first: int, extra: tuple) -> None:
        if ns == self.ns:
            self.messages += extra
        for pub, msg in zip(self.publishers[first:], extra):
            pub.publish(msg)

    def resend(self) -> None:
        for pub, msg in zip(self.publishers, self.messages):
            pub.publish(msg)


class AvicNode(Node):
    """A node built from a scenario; `finished` completes when it has done its part of a run.

    A subclass names itself and its parameters as class data, so that they are known without
    building the node (runtime.node_help: `--help`): NAME, the node's default name, and PARAMS,
    its own ParamSpecs; param_specs() adds COMMON. on_change: see runtime.declare_parameters.
    owns_run: the run's owner (plant_sim, servo_bridge), the one node that ends runs (/run_end,
    announce_end) and hears the faults the others latch (/run_fault, on_node_fault); the others
    stop on its /run_end. reports_faults: a node that latches faults of its own says so on
    /run_fault (report_fault).

    What the node is doing, for the person running the graph, goes through `tell` (its
    `<name>.progress` logger, which scripts/graph.sh relays): `ready` once it spins, and the
    run's owner its progress every PROGRESS_S of wall time (run_position) and at the end."""

    NAME: str = ""
    PARAMS: Sequence[ParamSpec] = ()

    @classmethod
    def param_specs(cls) -> list[ParamSpec]:
        """Every parameter the node declares and validates: COMMON, then PARAMS."""
        return COMMON + list(cls.PARAMS)

    def __init__(self, on_change=None, owns_run: bool = False, reports_faults: bool = False):
        settings = composed()
        self.delivery = DDS if settings is None else settings.delivery   # in a container: in-process
        super().__init__(self.NAME, **node_options())
        adopt_clock_subscription(self, lambda sub, callback, depth: self.delivery.adopt(self, sub, callback, depth))
        self.params = declare_parameters(self, self.param_specs(), on_change=on_change)
        self.scenario_overrides = {}   # `set`, then `rate_hz`: a node that reloads the scenario applies them too
        for name, parse in (("set", lambda v: parse_overrides(item for item in v if item)),
                            ("rate_hz", lambda v: rate_override(v) if v else {})):
            try:
                self.scenario_overrides.update(parse(self.params[name]))
            except ValueError as exc:
                raise ParameterError(name, self.params[name], str(exc)) from None
        try:
            self.scenario = load_scenario(self.params["scenario"], self.scenario_overrides)
        except ValueError as exc:
            raise ParameterError("scenario", self.params["scenario"], str(exc)) from None
        stop = self.params["stop_after_s"]
        # Steps 0..steps-1 as `avic sim` runs them (Scenario.steps), the last one stamped stop_ns;
        # None: no end.
        try:
            self.steps = None if stop < 0 else self.scenario.steps(stop)
        except ValueError as exc:
            raise ParameterError("stop_after_s", stop, str(exc)) from None
        self.stop_ns = None if self.steps is None else (self.steps - 1) * self.scenario.period_ns
        self.finished = Future()
        self._origin_ns = None         # run_ns: the first stamp this node saw
        self._ending = False           # winding down (done_at, /run_end): one linger timer
        self._diag = self.publisher(DiagnosticArray, "/diagnostics", PUBLISH_DEPTH)
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)   # for timers on the wall clock under sim time too
        self.dropped = 0               # messages refused by stamp_verdict
        self._pub_run_fault = None
        self._told = self.get_logger().get_child("progress")
        self._ended = False            # the run's owner: /run_end sent, its progress told for the last time
        self._ready_timer = self.create_timer(0.0, self._tell_ready, clock=self.wall)
        if owns_run:
            self.create_timer(PROGRESS_S, self.tell_progress, clock=self.wall)
            self._pub_run_end = self.publisher(DiagnosticArray, RUN_END, LATCHED)
            self.subscription(DiagnosticArray, RUN_FAULT, self._on_run_fault, LATCHED)
        else:
            self.subscription(DiagnosticArray, RUN_END, self._on_run_end, LATCHED)
            if reports_faults:
                self._pub_run_fault = self.publisher(DiagnosticArray, RUN_FAULT, LATCHED)

    paced = True
    """The run's owner: True if its run is not tied to the wall clock (lockstep), so that its
    progress gives the real-time factor (progress.run_line)."""

    def tell(self, text: str) -> None:
        """One line for the person running the graph (class doc): logged (info) on `<name>.progress`."""
        self._told.info(text)

    def _tell_ready(self) -> None:
        if self._ready_timer is None:   # an event queued before the timer went still calls back (EventsExecutor)
            return
        self.destroy_timer(self._ready_timer)
        self._ready_timer = None
        age = process_age_s()
        self.tell("ready" + (f", {age:.1f} s after its process started" if age is not None else ""))

    def run_position(self) -> tuple[int, float] | None:
        """The run's owner: (the run's time reached, ns from its first step; the wall seconds that
        took), None before the first step."""
        return None

    def tell_progress(self) -> None:
        """The run's owner: its progress line (progress.run_line) while it runs."""
        position = self.run_position()
        if position is None or self._ended:
            return
        ns, wall_s = position
        self.tell(run_line(ns / 1e9, None if self.stop_ns is None else self.stop_ns / 1e9, wall_s, self.paced))

    def every(self, period_s: float, callback):
        """callback() every period_s of wall time, for a cycle: paced by the spin loop (pacer)
        when this process spins in runtime's loop, else an rclpy timer on the wall clock.
        destroy_timer() ends either."""
        if PACER.driven:
            return PACER.every(period_s, callback)
        return self.create_timer(period_s, callback, clock=self.wall)

    def destroy_timer(self, timer) -> bool:
        """rclpy's, and a paced callback of every() cancelled."""
        if isinstance(timer, Paced):
            timer.cancel()
            return True
        return super().destroy_timer(timer)

    def publisher(self, msg_type, topic: str, qos_profile, **kw):
        """A publisher on `topic` (rclpy's create_publisher arguments), made by the node's delivery:
        in a container, one that also delivers in-process (intra_process)."""
        return self.delivery.publisher(self, msg_type, topic, qos_profile, **kw)

    def subscription(self, msg_type, topic: str, callback, qos_profile, **kw):
        """A subscription to `topic` (rclpy's create_subscription arguments, raw= too), made by
        the node's delivery: in a container, also served in-process (intra_process)."""
        return self.delivery.subscription(self, msg_type, topic, callback, qos_profile, **kw)

    def subscribers(self, topic: str) -> int:
        """The topic's subscribers: rclpy's count, and in a container the composed subscribers that
        in-process delivery serves and the bus's tap (intra_process)."""
        return self.delivery.subscribers(self, topic)

    def after_answer(self, work) -> None:
        """work() once the chain's command for this step is out (in a container: intra_process,
        `defer`), or at once outside one: building and publishing what only observers read."""
        self.delivery.after_answer(self, work)

    def hold_deferred(self) -> None:
        """In a container: the publications held back for other processes (intra_process) go out
        on send_deferred() only (or when the outbox is full), no longer once the chain's command
        is delivered: for a node whose cycle sends them while it waits for I/O (servo_bridge in
        free-run). Outside a container, nothing."""
        self.delivery.hold()

    def send_deferred(self) -> None:
        """After hold_deferred(): the publications held back for other processes go out over DDS
        now. A cyclic node calls it once its cycle's output is out, where it would otherwise wait."""
        self.delivery.send_held()

    def now_ns(self) -> int:
        """This node's clock in ns (ROS time: /clock's under use_sim_time), as
        get_clock().now().nanoseconds without building an rclpy Time (~2 us, at every message)."""
        return now_ns(self.get_clock())

    def stamp_verdict(self, topic: str, ns: int, answered_ns: int, clock_ns: int | None = None) -> str:
        """lockstep.classify of a message stamped ns against this node's clock (or clock_ns);
        a stale one is logged (info), one ahead of the clock warned about, both throttled."""
        clock_ns = self.now_ns() if clock_ns is None else clock_ns
        verdict = classify(ns, answered_ns, clock_ns)
        if verdict in (STALE, AHEAD):
            self.dropped += 1
            line = f"{drop_reason(topic, ns, verdict, answered_ns, clock_ns)} ({self.dropped} dropped so far)"
            if verdict == AHEAD:  # two call sites: rclpy keeps one severity per site
                self.get_logger().warn(line, throttle_duration_sec=1.0)
            else:
                self.get_logger().info(line, throttle_duration_sec=1.0)
        return verdict

    def new_step(self, topic: str, ns: int, reply: StepReply, clock_ns: int | None = None,
                 resend: bool = True) -> bool:
        """True if the message stamped ns starts a step this node has not answered (stamp_verdict
        against reply.ns); a resent step is answered again from `reply` if `resend`."""
        verdict = self.stamp_verdict(topic, ns, reply.ns, clock_ns)
        if verdict == REPEAT and resend:
            reply.resend()
        return verdict == NEW

    def watch_ready(self, on_ready=None) -> dict:
        """{topic: False} for every `wait_ready` topic (WAIT_READY), updated with the Bool each
        carries; on_ready(topic) after each update."""
        ready = {t: False for t in self.params["wait_ready"] if t}

        def update(msg, topic):
            ready[topic] = msg.data
            if on_ready is not None:
                on_ready(topic)

        for topic in ready:
            self.subscription(Bool, topic, lambda m, t=topic: update(m, t), LATCHED)
        return ready

    def watch_answers(self) -> StepAnswers:
        """A lockstep.StepAnswers kept up to date from the chain's /wrench and /commanded_pose
        (their stamps only): raw subscriptions over DDS, typed in a container, where the local
        delivery hands the message itself (a raw one would serialize it, ~20 us each); the owner
        of the steps adds /joint_command itself."""
        answers = StepAnswers()
        raw = not self.delivery.local
        for (topic, _), kind in zip(CHAIN, (WrenchStamped, PoseStamped)):
            stamp = stamp_ns if raw else (lambda msg: to_ns(msg.header.stamp))
            self.subscription(kind, topic, lambda data, t=topic, stamp=stamp: answers.saw(t, stamp(data)), 10,
                              raw=raw)
        return answers

    def report(self, level: str, message: str, values: dict, ns: int | None = None) -> None:
        ns = self.now_ns() if ns is None else ns
        self._diag.publish(diagnostics(self.get_name(), level, message, values, ns))

    def announce_end(self, message: str, failed: bool, ns: int | None = None) -> None:
        """The run's owner: /run_end (RUN_END) says the run is over, and if it failed, why; a
        complete run's last progress line is told."""
        ns = self.now_ns() if ns is None else ns
        if not failed:
            self.tell_progress()
        self._ended = True
        self._pub_run_end.publish(diagnostics(self.get_name(), "error" if failed else "ok", message, {}, ns))

    def fail_run(self, reason: str, failure: BaseException | None = None) -> None:
        """The run's owner ends a failed run: /run_end says why, then `finished` completes with
        `failure` (run() prints it) or, if None, with exit code 1 and `reason` logged."""
        if self.finished.done():
            return
        self.announce_end(reason, failed=True)
        if failure is None:
            self.get_logger().error(reason)
            self.finished.set_result(1)
        else:
            self.finished.set_exception(failure)

    def report_fault(self, cause: str, ns: int | None = None) -> None:
        """A node that is not the run's owner (reports_faults) latched a fault the run cannot go
        on with: /run_fault (RUN_FAULT) tells the owner, which fails the run naming it."""
        ns = self.now_ns() if ns is None else ns
        self._pub_run_fault.publish(diagnostics(self.get_name(), "error", cause, {}, ns))

    def _on_run_fault(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        if not self.finished.done():
            self.on_node_fault(status.hardware_id, status.message)

    def on_node_fault(self, node: str, cause: str) -> None:
        """The run's owner: `node` latched a fault (/run_fault). Default: the run fails at once,
        naming it (servo_bridge first latches it in the bridge, which quick-stops the drives)."""
        self.fail_run(f"{node}: {cause}")

    def _on_run_end(self, msg: DiagnosticArray) -> None:
        status = msg.status[0]
        if self.finished.done():
            return
        if status.level == DiagnosticStatus.OK:
            self.on_run_complete()
            return
        self.get_logger().error(f"the run failed ({status.hardware_id}: {status.message}): stopping")
        self.on_run_failed(f"{status.hardware_id}: {status.message}")
        self.create_timer(FAILED_LINGER_S, self._finish, clock=self.wall)

    def on_run_failed(self, reason: str) -> None:
        """Hook: the run's owner said on /run_end that the run failed (the node stops next)."""

    def on_run_complete(self) -> None:
        """Hook: the run's owner said on /run_end that the run is complete. Each node ends on its
        own last step (done_at); one that missed it (a free-run step lost, a late start) winds
        down here."""
        self._wind_down()

    def run_ns(self, ns: int) -> int:
        """A stamp counted from the run's start, the first stamp this node saw: with sim time the
        stamps already start at 0, in free-run they are the wall clock (ns since the epoch)."""
        if self._origin_ns is None:
            self._origin_ns = ns
        return ns - self._origin_ns

    def done_at(self, ns: int) -> bool:
        """True once ns (from the run's start: run_ns) is the run's last step or past it; the node
        then winds down (LINGER_S of wall time for its last messages, then `finished`)."""
        if self.stop_ns is None or ns < self.stop_ns or self.finished.done():
            return False
        self._wind_down()
        return True

    def _wind_down(self) -> None:
        if not self._ending:
            self._ending = True
            self.create_timer(LINGER_S, self._finish, clock=self.wall)

    def _finish(self) -> None:
        if not self.finished.done():
            self.on_finish()
            self.finished.set_result(0)

    def on_finish(self) -> None:
        """Hook: last words before the node stops (e.g. a final diagnostics report)."""

    def release(self) -> None:
        """Close what the node holds outside ROS (teardown.Releasing): run() calls it after the
        spin, before the DDS tear-down, and destroy_node() too. Idempotent; default: nothing."""

    def destroy_node(self):
        self.release()
        return super().destroy_node()
