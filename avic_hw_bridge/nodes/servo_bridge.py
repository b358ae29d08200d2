"""servo_bridge: /joint_command -> the joint drives over CAN -> /joint_states (replaces plant_sim).

A thin node over avic_hw_bridge.bridge.BridgeLoop with a drive bus of a profile in
avic_hw_bridge.drives.profiles: `epos4` (CiA 402 cyclic synchronous position,
avic_hw_bridge.drives.epos4) or `myrio` (the myRIO PID protocol, docs/myrio_can_protocol.md,
avic_hw_bridge.drives.myrio), on any python-can interface (socketcan, pcan,
kvaser, slcan, virtual, udp_multicast, ...), or avic_udp (avic_hw_bridge.udp_can: the emulated
bus run_hw.sh --emulate uses).

/joint_states: names joint1..jointn, frame base_link, position (rad), velocity (rad/s) and
effort (joint N m) as the drives reported them at the SYNC of the step, exactly the fields
plant_sim publishes. Stamps:
- timing `free-run` (real drives): the wall clock (ns since the epoch) at the SYNC; the
  other nodes then run on the wall clock too (use_sim_time false), and `stop_after_s` counts
  from the first step;
- timing `lockstep` (emulated drives only: the emulator steps its plant per SYNC): t_k =
  k x period from 0 and /clock is published, so the graph runs on sim time as with plant_sim;
  step k+1's SYNC waits for the /joint_command stamped t_k; step k is resent every
  `resend_timeout_s` while waiting, and after `max_resends` resends the run fails (exit code
  1) naming the node that went silent (the bridge watches the stamps of /wrench and
  /commanded_pose, as plant_sim does).
A /joint_command stamped ahead of the newest joint state, or older than the newest command,
is logged and dropped (avic_ros.lockstep).
The bridge itself never waits on ROS in free-run: the spin loop of the node's process runs one
cycle a period on the wall clock (AvicNode.every, avic_ros.pacer; BridgeLoop.tick: SYNC,
feedback, /joint_states) and uses the newest command; in a composed process the chain then
answers on that same thread. Lockstep cycles
in a thread of the loop's own.

A managed node (avic_ros.lifecycle; /servo_bridge/change_state, get_state):
- configure: open the bus, SDO set-up, PDO mapping, NMT, heartbeat checks (a drive that does
  not answer: back to unconfigured, the reason logged and on /diagnostics);
- activate: the cycle starts once the graph is up (expected_subscribers, wait_ready) and the
  bridge enables the drives (a fault if they are not enabled within enable_timeout_s);
- deactivate: the cycle stops, then quick stop, then disable (Bridge DISABLING, INIT), the bus
  kept; a later activate enables the drives again and re-arms the watchdog;
- cleanup: quick stop, power off, NMT pre-operational, bus closed; shutdown: from any state.
`autostart` (default true) steps it to active when it starts; the scripts step it themselves.

A latched fault (FAULT, or QUICK_STOP by the watchdog) ends the run: the drives are
quick-stopped, the fault goes to /diagnostics, and once every drive that is alive has reported
the quick stop (Bridge.stopped; at most STOP_WAIT_S) /run_end says `<the latched causes>;
drives quick-stopped` (the other nodes stop, the recorder closes its file with it) and the node
exits 1 FAULT_LINGER_S later with the same line. Besides the drives' own faults, a lockstep
step whose feedback was lost latches (BridgeLoop), and so does a fault another node latched
(/run_fault, AvicNode.on_node_fault: ft_sensor_driver's `F/T fault latched: ...`), named by
its node. With `end_on_fault` false it stays latched until ~/reset (std_srvs/Trigger), which
clears latched faults and re-enables. Transitions, EMCYs (code, register, text) and faults
go to /diagnostics at once, a status summary every second.
"""
from __future__ import annotations

import json
import sys
import time

from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from avic_control.realtime import intent_line
from avic_hw_bridge.bridge import HardwareFault
from avic_hw_bridge.drives.profiles import DRIVES
from avic_hw_bridge.hardware import BusConfig, DriveConfig, open_drive_bus
from avic_ros.lifecycle import AvicLifecycleNode
from avic_ros.lockstep import NEW, REPEAT
from avic_ros.messages import joint_state, to_ns, to_time
from avic_ros.node import WAIT_READY
from avic_ros.runtime import ParameterError, ParamSpec, run
from avic_ros.topics import PUBLISH_DEPTH, joint_names

FAULT_LINGER_S = 0.2
"""Wall time between the end of a faulted run (/run_end) and the node's end: its /diagnostics,
published at the latch, reach the recorder (the run must end within 1 s of the fault)."""
STOP_WAIT_S = 1.0
"""Wall time a faulted run waits for every drive that is alive to report its quick stop
(Bridge.stopped) before it ends saying which did not."""

INT_ARRAY = Parameter.Type.INTEGER_ARRAY
DOUBLE_ARRAY = Parameter.Type.DOUBLE_ARRAY

SPECS = [
    ParamSpec("interface", str, "virtual", "python-can interface (socketcan, pcan, kvaser, slcan, virtual, "
              "udp_multicast, avic_udp: avic_hw_bridge.udp_can, ...)", read_only=True),
    ParamSpec("channel", str, "avic", "python-can channel (can0, PCAN_USBBUS1, an ff11:: group for "
              "udp_multicast or avic_udp, ...)", read_only=True),
    ParamSpec("bitrate", int, 1000000, "CAN bit rate (bit/s) of an interface opened with one (pcan, kvaser, "
              "slcan, ...); 0: leave the interface's. socketcan takes the link's (ip link set can0 type can "
              "bitrate N)", range=(0, 8000000), read_only=True),
    ParamSpec("udp_port", int, 43113, "udp_multicast and avic_udp only: UDP port", range=(1024, 65535), read_only=True),
    ParamSpec("profile", str, "epos4", "drive profile", choices=tuple(DRIVES), read_only=True),
    # The three arrays below are read at start only; not read_only because declare_parameters sets an
    # empty array's type after declaring it, which rclpy refuses for a read-only parameter.
    ParamSpec("node_ids", INT_ARRAY, [], "epos4: CANopen node id of each joint; []: 1..n", range=(1, 127)),
    ParamSpec("master_node_id", int, 127, "epos4: node id of the bridge's heartbeat", range=(1, 127), read_only=True),
    ParamSpec("myrio_base_id", int, 0x100, "myrio: base CAN id of the protocol", range=(0, 0x7A0), read_only=True),
    ParamSpec("counts_per_rev", int, 4096, "encoder increments per motor revolution (4 x lines)",
              range=(1, 1 << 24), read_only=True),
    ParamSpec("gear_ratio", float, 0.0, "motor turns per joint turn; 0: the scenario's robot.motor.gear_ratio",
              range=(0.0, 1e4), read_only=True),
    ParamSpec("directions", INT_ARRAY, [], "+1/-1 per joint (drive counts vs joint angle); []: all +1",
              range=(-1, 1)),
    ParamSpec("offsets_rad", DOUBLE_ARRAY, [], "joint angle at increment 0, per joint; []: all 0"),
    ParamSpec("velocity_unit", str, "rpm", "epos4 velocity unit of 0x606C", choices=("rpm", "inc/s"), read_only=True),
    ParamSpec("rated_torque_mNm", float, 93.4, "motor rated torque (0x6076) for the effort", range=(0.001, 1e6),
              read_only=True),
    ParamSpec("qd_max_rad_s", float, 3.0, "joint speed limit: commands are rate-limited to it", range=(0.001, 100.0),
              read_only=True),
    ParamSpec("command_timeout_s", float, 0.05, "watchdog: quick stop after this long without a command",
              range=(0.002, 10.0), read_only=True),
    ParamSpec("enable_timeout_s", float, 2.0, "fault if the drives are not enabled after this (and fail a "
              "deactivate that has not disabled them after this)", range=(0.01, 60.0), read_only=True),
    ParamSpec("heartbeat_ms", int, 50, "epos4: heartbeat period of the drives and of the bridge", range=(1, 10000),
              read_only=True),
    ParamSpec("heartbeat_timeout_s", float, 0.25, "a drive silent this long is lost (quick stop of the others)",
              range=(0.002, 10.0), read_only=True),
    ParamSpec("following_error_rad", float, 0.1, "following-error limit (drive window and bridge check)",
              range=(1e-4, 10.0), read_only=True),
    ParamSpec("tpdo2_every", int, 4, "epos4: velocity + torque TPDO every this many SYNCs (bus load)",
              range=(1, 240), read_only=True),
    ParamSpec("timing", str, "free-run", "free-run (wall clock) or lockstep (emulated drives only)",
              choices=("free-run", "lockstep"), read_only=True),
    ParamSpec("fifo_priority", int, 0, "free-run: SCHED_FIFO priority of the executor thread the cycle "
              "runs on, where the OS permits it; 0: not (avic_control.realtime)", range=(0, 99), read_only=True),
    ParamSpec("lock_memory", bool, True, "free-run: lock the process's memory (mlockall) before the first "
              "cycle; false: not (avic_control.realtime)", read_only=True),
    ParamSpec("cpu_latency_us", int, -1, "free-run: hold a CPU latency request of this many us "
              "(/dev/cpu_dma_latency) while the cycles run, 0: idle CPUs poll, waking faster and cheaper, "
              "at the cost of power; < 0: none (avic_control.realtime)", range=(-1, 1_000_000), read_only=True),
    ParamSpec("resend_timeout_s", float, 0.2, "lockstep: resend the current step after this wall time",
              range=(0.001, 10.0), read_only=True),
    ParamSpec("max_resends", int, 25, "lockstep: fail the run when a step is still unanswered after this "
              "many resends (the error names the node that went silent)", range=(1, 1_000_000), read_only=True),
    ParamSpec("end_on_fault", bool, True, "a latched fault ends the run (exit code 1); false: it stays latched "
              "until ~/reset (commissioning)", read_only=True),
    ParamSpec("expected_subscribers", int, 2, "start once /joint_states has this many subscribers", range=(0, 100)),
    WAIT_READY,
    ParamSpec("discovery_timeout_s", float, 30.0, "give up if the graph is not complete by then", range=(0.1, 600.0)),
]


class ServoBridge(AvicLifecycleNode):
    NAME = "servo_bridge"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(owns_run=True)
        p = self.params
        sc = self.scenario
        n = len(sc.robot["arm"]["lengths_m"])
        for name in ("node_ids", "directions", "offsets_rad"):
            if p[name] and len(p[name]) != n:
                raise ParameterError(name, p[name], f"needs {n} values (one per joint) or []")
        if p["directions"] and any(d not in (1, -1) for d in p["directions"]):
            raise ParameterError("directions", p["directions"], "each must be +1 or -1")
        self.n = n
        self.names = joint_names(n)
        self.lockstep = p["timing"] == "lockstep"
        self.paced = self.lockstep
        self.drive = DriveConfig.from_scenario(
            sc, profile=p["profile"], node_ids=p["node_ids"] or None, master_node_id=p["master_node_id"],
            myrio_base_id=p["myrio_base_id"], counts_per_rev=p["counts_per_rev"], gear_ratio=p["gear_ratio"] or None,
            directions=p["directions"] or None, offsets_rad=p["offsets_rad"] or None,
            velocity_unit=p["velocity_unit"], rated_torque_mNm=p["rated_torque_mNm"], qd_max_rad_s=p["qd_max_rad_s"],
            command_timeout_s=p["command_timeout_s"], enable_timeout_s=p["enable_timeout_s"],
            heartbeat_ms=p["heartbeat_ms"], heartbeat_timeout_s=p["heartbeat_timeout_s"],
            following_error_rad=p["following_error_rad"], tpdo2_every=p["tpdo2_every"])
        self.bus_cfg = BusConfig(p["interface"], p["channel"], p["bitrate"], p["udp_port"])
        self.pub_js = self.publisher(JointState, "/joint_states", PUBLISH_DEPTH)
        self.pub_clock = self.publisher(ClockMsg, "/clock", PUBLISH_DEPTH) if self.lockstep else None
        self.sub_cmd = self.subscription(JointState, "/joint_command", self.on_command, 10)
        self.create_service(Trigger, "~/reset", self.on_reset)
        self.answers = self.watch_answers()
        if not self.lockstep:   # composed: the DDS copies go out in the wait for the drives (on_sent)
            self.hold_deferred()
        self.hw = None          # configure .. cleanup
        self.loop = None
        self.cycle_timers = []  # activate .. deactivate: the discovery, then (free-run) the cycle
        self.ns0 = None
        self.first_state_at = None   # monotonic time of the first /joint_states
        self.started = False
        self.ending = False
        self.latched = None     # (the latched fault, when): the run ends once the drives report the stop
        self.latest_ns = None
        self.published = 0
        self._t_start = time.monotonic()
        self.ready = self.watch_ready()
        self.create_timer(1.0, self.report_status, clock=self.wall)
        self.create_timer(0.02, self.check_end, clock=self.wall)
        self.autostart()

    # --- lifecycle (avic_ros.lifecycle) -------------------------------------
    def configure(self) -> None:
        p = self.params
        self.hw = open_drive_bus(self.bus_cfg, self.drive)          # configures the drives (SDO, PDO, NMT)
        self.loop = self.hw.make_loop(timing=p["timing"], resend_timeout_s=p["resend_timeout_s"],
                                      max_resends=p["max_resends"], answers=self.answers, steps=self.steps,
                                      fifo_priority=p["fifo_priority"], lock_memory=p["lock_memory"],
                                      cpu_latency_us=p["cpu_latency_us"], gate=lambda: all(self.ready.values()),
                                      on_state=self.on_state, on_event=self.on_event, on_sent=self.send_deferred,
                                      on_clock=self.on_clock if self.lockstep else None)
        self.tell(f"{self.drive.profile} drives configured on the {self.bus_cfg.describe()}")

    def activate(self) -> None:
        self._t_start = time.monotonic()
        self.cycle_timers.append(self.create_timer(0.05, self.try_start, clock=self.wall))

    def deactivate(self) -> None:
        self._stop_cycle()
        ok, message = self.loop.disable(self.params["enable_timeout_s"])
        if not ok:
            raise HardwareFault(message)
        self.get_logger().info(f"deactivated: {message}")

    def cleanup(self) -> None:
        if self.loop is not None:
            self._stop_cycle()
            self.loop.bridge.stop(time.monotonic())
        if self.hw is not None:
            self.hw.close()    # quick stop, power off, bus closed
        self.hw = self.loop = None

    def _stop_cycle(self) -> None:
        for timer in self.cycle_timers:
            self.destroy_timer(timer)
        self.cycle_timers.clear()
        self.loop.stop()
        self.started = False

    def try_start(self) -> None:
        if self.started:   # an event of the timer queued before its cancel() still calls back (EventsExecutor)
            return
        ready = (self.pub_js.get_subscription_count() >= self.params["expected_subscribers"]
                 and (self.sub_cmd.get_publisher_count() >= 1 or self.params["expected_subscribers"] == 0)
                 and (self.lockstep or all(self.ready.values())))   # lockstep: the loop holds step 0
        if not ready:
            if time.monotonic() - self._t_start > self.params["discovery_timeout_s"]:
                self.fail_run(f"the graph did not come up: {self.pub_js.get_subscription_count()} "
                              f"/joint_states subscribers, {self.sub_cmd.get_publisher_count()} "
                              f"/joint_command publishers, not ready: {[t for t, ok in self.ready.items() if not ok]}")
            return
        self.started = True
        self.destroy_timer(self.cycle_timers.pop())
        if not self.lockstep:   # the loop's start takes them (BridgeLoop._prepare): said first
            intent = self.realtime_intent()
            if intent:
                self.get_logger().info(intent)
        self.loop.start(thread=self.lockstep)
        if not self.lockstep:   # the cycle on this node's executor thread, as plant_sim's tick
            self.cycle_timers.append(self.every(self.loop.period_s, self.loop.tick))
        self.tell(f"running ({self.params['timing']})")

    # --- from the loop (its thread in lockstep, this executor in free-run) ----------------
    def on_clock(self, ns: int) -> None:
        self.pub_clock.publish(ClockMsg(clock=to_time(ns)))

    def on_state(self, ns: int, q, qd, effort) -> None:
        if self.finished.done():
            return
        self.pub_js.publish(joint_state(ns, q, qd, effort))
        self.published += 1
        if self.ns0 is None:
            self.ns0, self.first_state_at = ns, time.monotonic()
        self.latest_ns = ns - (0 if self.lockstep else self.ns0)   # done_at runs in the executor: check_end

    def run_position(self) -> tuple[int, float] | None:
        if self.latest_ns is None:
            return None
        return self.latest_ns, time.monotonic() - self.first_state_at

    def on_event(self, level: str, message: str, values: dict) -> None:
        log = self.get_logger()
        if level == "error":
            log.error(message)
        elif level == "warn":
            log.warn(message)
        else:
            log.info(message)
        self.report(level, message, values)

    # --- ROS side -------------------------------------------------------------------
    def check_end(self) -> None:
        if self.loop is None:
            return
        if self.loop.failed is not None and not self.finished.done():
            self.fail_run(str(self.loop.failed), self.loop.failed)   # the drives are quick-stopped by close()
            self.log_summary()
            return
        if self.ending:
            return
        bridge = self.loop.bridge
        fault = bridge.latched()
        if fault is None:
            self.latched = None
        elif self.params["end_on_fault"]:
            if self.latched is None:
                self.latched = (fault, time.monotonic())
                self.get_logger().error(f"ending the run: {fault}: quick-stopping the drives")
            fault, since = self.latched
            waited = time.monotonic() - since
            if not bridge.stopped() and waited < STOP_WAIT_S:
                return
            self.ending = True
            unstopped = ", ".join(map(str, bridge.unstopped()))
            stopped = (f"drives told to quick-stop, drive(s) {unstopped} not reporting it after {STOP_WAIT_S:g} s"
                       if unstopped else "drives quick-stopped")
            failure = HardwareFault(f"{fault}; {stopped}")
            self.announce_end(str(failure), failed=True)   # the other nodes and the recorder end now
            self.log_summary()
            self.create_timer(FAULT_LINGER_S, lambda: self.finished.done() or self.finished.set_exception(failure),
                              clock=self.wall)
            return
        if self.lockstep:   # the loop ran the steps plant_sim would and stopped
            self.ending = self.loop.completed.is_set() and self.done_at(self.stop_ns)
        else:
            self.ending = self.latest_ns is not None and self.done_at(self.latest_ns)
        if self.ending:
            self.announce_end("run complete", failed=False)

    def on_node_fault(self, node: str, cause: str) -> None:
        """Another node latched a fault (/run_fault): the bridge latches it as a drive's (FAULT,
        the drives quick-stopped) and check_end ends the run naming it; with the loop not
        cycling the run fails at once."""
        cause = f"{node}: {cause}"
        if self.ending:
            return
        if self.loop is None or not self.started:
            self.fail_run(cause)
            return
        self.loop.fault(cause)   # the bridge's FAULT event logs it and puts it on /diagnostics

    def on_command(self, msg: JointState) -> None:
        if self.loop is None:
            return
        if msg.name and list(msg.name) != self.names:
            self.loop.bridge.counters.rejected += 1
            return
        ns = to_ns(msg.header.stamp)
        self.answers.saw("/joint_command", ns)
        if self.stamp_verdict("/joint_command", ns, self.loop.command_ns, self.loop.published_ns) in (NEW, REPEAT):
            self.loop.set_command(ns, msg.position, msg.velocity)

    def on_reset(self, request, response):
        if self.loop is None:
            response.success, response.message = False, "not configured"
            return response
        response.success, response.message = self.loop.reset()
        self.report("ok" if response.success else "warn", f"~/reset: {response.message}", self.loop.bridge.status())
        return response

    def report_status(self) -> None:
        if self.loop is None:
            return
        st = self.loop.bridge.status()
        level = {"FAULT": "error", "QUICK_STOP": "error"}.get(st["state"], "ok")
        self.report(level, st["state"], {**st, **self.hw.bus.diagnostics(), **self.hw.timing(self.loop),
                                         "published": self.published})

    def on_finish(self) -> None:
        self.report_status()
        self.get_logger().info(f"done: {self.loop.bridge.status() if self.loop else 'not configured'}")
        if self.loop is not None:
            self.get_logger().info(f"timing of the run: {json.dumps(self.hw.timing(self.loop, last=None))}")
        self.log_summary()

    def realtime_intent(self) -> str | None:
        """What the free-run cycle is about to take (SCHED_FIFO, the memory lock, a CPU latency
        request) and the parameters that turn each off (realtime.intent_line); None if nothing is
        asked for."""
        intent = intent_line(self.params["fifo_priority"], self.params["lock_memory"],
                             fifo_off="fifo_priority:=0", lock_off="lock_memory:=false",
                             cpu_latency_us=self.params["cpu_latency_us"], latency_off="cpu_latency_us:=-1")
        return intent and f"{intent} (servo_bridge parameters; run_hw.sh: --params-file)"

    def log_summary(self) -> None:
        """The run's end for people, one `end: ` line each (run_hw.sh prints them): the bus in
        words, what real-time practice took effect (free-run), then Bridge.summary (a
        `warning:` line at level warn)."""
        if self.loop is None:
            return
        log = self.get_logger()
        log.info(f"end: bus              {self.bus_cfg.describe()}")
        if self.loop.realtime is not None:
            rt = self.loop.realtime
            log.info(f"end: real time        scheduler {rt.scheduler}; memory {rt.memory}; CPU idle {rt.cpu_idle}")
        for line in self.loop.bridge.summary(None if self.lockstep else self.loop.stats.skipped):
            if line.startswith("warning:"):   # rclpy: one severity per call site
                log.warn(f"end: {line}")
            else:
                log.info(f"end: {line}")


def main(args=None):
    return run(ServoBridge, args)


if __name__ == "__main__":
    sys.exit(main())
