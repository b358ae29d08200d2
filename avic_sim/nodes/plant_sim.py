"""plant_sim: arm + motors + PID servo + environment + F/T sensor model (avic_control.loop).

Publishes /clock, /joint_states and /ft_sensor/raw for step k and integrates to k+1 with the
/joint_command stamped t_k. Lockstep (default): it waits for that command, so the run is
deterministic; it resends step k every `resend_timeout_s` of wall time while waiting (a lost
message cannot deadlock the loop), and fails (exit code 1) when step k is still unanswered
after `max_resends` resends, naming the node that went silent: it watches the newest stamp on
/wrench and /commanded_pose too (raw, the stamp only). Free-run: it steps on the wall clock
every control period with the newest command and counts a deadline miss when the command for
the step it published has not arrived in time.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from avic_control.build import build_plant, build_sensor
from avic_control.robot_model import tool_angle
from avic_control.timebase import TickGrid, seconds
from avic_ros.lockstep import NEW, Resends, StepUnanswered, unanswered
from avic_ros.messages import joint_state, to_ns, to_time, wrench_stamped
from avic_ros.node import WAIT_READY, AvicNode
from avic_ros.runtime import ParamSpec, run
from avic_ros.topics import PUBLISH_DEPTH, SENSOR_FRAME


def _wait_for_ok(items):
    """TOPIC=COUNT items"""
    for item in items:
        topic, _, count = item.partition("=")
        if not topic.startswith("/") or not count.isdigit():
            return f"{item!r} is not TOPIC=COUNT"


WAIT_TELL_S = 3.0
"""Wall time between two lines saying what the start still waits for."""

SPECS = [
    ParamSpec("lockstep", bool, True, "step only when the command for the current step arrived "
              "(deterministic); false: step on the wall clock (free-run)", read_only=True),
    ParamSpec("resend_timeout_s", float, 0.2, "lockstep: resend the current step after this wall time",
              range=(0.001, 10.0)),
    ParamSpec("max_resends", int, 25, "lockstep: fail the run when a step is still unanswered after this "
              "many resends (the error names the node that went silent)", range=(1, 1_000_000)),
    ParamSpec("wait_for", Parameter.Type.STRING_ARRAY, ["/joint_states=2", "/wrench=2", "/commanded_pose=2"],
              "start once each topic has this many subscribers in the graph (TOPIC=COUNT), then "
              "settle_s more", validator=_wait_for_ok),
    WAIT_READY,
    ParamSpec("settle_s", float, 0.1, "wall time between a complete graph and the first step, for the "
              "remaining endpoint matches", range=(0.0, 60.0)),
    ParamSpec("discovery_timeout_s", float, 30.0, "give up if the graph is not complete by then",
              range=(0.1, 600.0)),
]


class PlantSim(AvicNode):
    NAME = "plant_sim"
    PARAMS = SPECS

    def __init__(self):
        super().__init__(owns_run=True)
        sc = self.scenario
        self.plant = build_plant(sc)
        self.plant.warm_up()
        self.sensor = build_sensor(sc)
        self.period_ns = sc.period_ns
        self.lockstep = self.params["lockstep"]
        self.paced = self.lockstep
        self.pub_clock = self.publisher(ClockMsg, "/clock", PUBLISH_DEPTH)
        self.pub_js = self.publisher(JointState, "/joint_states", PUBLISH_DEPTH)
        self.pub_raw = self.publisher(WrenchStamped, "/ft_sensor/raw", PUBLISH_DEPTH)
        self.sub_cmd = self.subscription(JointState, "/joint_command", self.on_command, 10)
        self.answers = self.watch_answers()
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.k = 0
        self.started = False
        self.last_sent = 0.0
        self.command = None          # (q_cmd, qd_cmd) for step k
        self.last_command = None
        self.deadline_misses = 0
        self.grid = TickGrid(self.scenario.period_s)   # free-run: the periods with no step (tick)
        self.cycle_s = []
        self.resends = Resends(self.params["resend_timeout_s"], self.params["max_resends"])
        self._t_start = time.monotonic()
        self._ready_at = None
        self._run_start = None
        self._run_end = None
        self.command_ns = -1         # free-run: stamp of self.command
        self._waiting = (None, 0.0)  # what the start waits for, told when it changes or WAIT_TELL_S later
        self.ready = self.watch_ready(self.on_ready)
        self.discovery = self.create_timer(0.05, self.try_start, clock=self.wall)

    # --- start-up -----------------------------------------------------------------------
    def try_start(self) -> None:
        """Publish step 0 when every topic of `wait_for` has its subscribers and /joint_command a
        publisher (then settle_s more). The plant stays at step 0, resending it, until every
        `wait_ready` topic said true: the recorder says so once it has received step 0 on every
        topic, i.e. once every pairwise match the plant cannot see is proven."""
        if self.started:   # an event of the timer queued before its cancel() still calls back (EventsExecutor)
            return
        counts = {item.partition("=")[0]: int(item.partition("=")[2]) for item in self.params["wait_for"]}
        short = {t: f"{self.subscribers(t)}/{c}" for t, c in counts.items() if self.subscribers(t) < c}
        if self.sub_cmd.get_publisher_count() < 1:
            short["/joint_command publishers"] = "0/1"
        if short:
            self._ready_at = None
            self.tell_waiting("waiting for the graph: " + ", ".join(
                (t if t.endswith(" publishers") else f"{t} subscribers") + f" {n}" for t, n in short.items()))
            if time.monotonic() - self._t_start > self.params["discovery_timeout_s"]:
                self.fail_run(f"the graph did not come up: {short}")
            return
        if self._ready_at is None:
            self._ready_at = time.monotonic()
        if time.monotonic() - self._ready_at < self.params["settle_s"]:
            return
        self.started = True
        self.discovery.cancel()
        self._run_start = time.monotonic()
        self.tell(f"graph complete; running {self.scenario.name} for {self.steps or 'unlimited'} steps "
                  f"({'lockstep' if self.lockstep else 'free-run'})" +
                  (f", step 0 held until {', '.join(self.ready)}" if self.ready else ""))
        self.publish_step()
        self.create_timer(self.params["resend_timeout_s"] / 2, self.resend, clock=self.wall)
        if not self.lockstep:
            self.every(self.scenario.period_s, self.tick)

    def tell_waiting(self, what: str) -> None:
        """Tell what the start waits for when that changes, and again every WAIT_TELL_S."""
        told, at = self._waiting
        if what != told or time.monotonic() - at >= WAIT_TELL_S:
            self._waiting = (what, time.monotonic())
            self.tell(what)

    def run_position(self) -> tuple[int, float] | None:
        if self._run_start is None or self.k == 0:
            return None
        return (self.k - 1) * self.period_ns, (self._run_end or time.monotonic()) - self._run_start

    def on_ready(self, topic: str) -> None:
        if self.lockstep and self.k == 0 and self.command is not None and all(self.ready.values()):
            self.advance(self.command)  # step 0's command arrived while the plant was held

    @property
    def held(self) -> bool:
        """At step 0 until every wait_ready topic said true."""
        return self.k == 0 and not all(self.ready.values())

    # --- one step -----------------------------------------------------------------------
    def publish_step(self) -> None:
        """Measure and publish step k (the sensor is sampled exactly once per step)."""
        ns = self.k * self.period_ns
        q = self.plant.q
        raw = self.sensor.measure(self.plant.tool_force, tool_angle(q))
        stamp = to_time(ns)
        self._msgs = (ClockMsg(clock=stamp), joint_state(ns, q, self.plant.qd, self.plant.effort),
                      wrench_stamped(ns, raw, SENSOR_FRAME))
        self.resends.sent()
        self.send()

    def send(self) -> None:
        clock, js, raw = self._msgs
        self.last_sent = time.monotonic()
        self.pub_clock.publish(clock)
        self.pub_js.publish(js)
        self.pub_raw.publish(raw)

    def resend(self) -> None:
        if self.held and not self.finished.done() and \
                time.monotonic() - self._run_start > self.params["discovery_timeout_s"]:
            self.fail_run(f"held at step 0 for {self.params['discovery_timeout_s']:g} s: not ready: "
                          f"{[t for t, ok in self.ready.items() if not ok]}")
            return
        if self.started and not self.finished.done() and (self.lockstep or self.held) and \
                self.resends.left_s() <= 0:
            ns = self.k * self.period_ns
            try:
                self.resends.take(lambda n: unanswered(self.k, ns, n, self.resends.timeout_s, self.answers), self.held)
            except StepUnanswered as exc:
                self.report("error", str(exc), self.summary(), ns)
                self.fail_run(str(exc), exc)  # run() prints it, exit code 1
                return
            self.send()

    def on_command(self, msg: JointState) -> None:
        if not self.started:
            return
        ns, now_ns = to_ns(msg.header.stamp), self.k * self.period_ns
        self.answers.saw("/joint_command", ns)
        cmd = (np.array(msg.position), np.array(msg.velocity) if msg.velocity else None)
        if self.lockstep:
            # only step k's command: an earlier one is a duplicate, a later one no step of this run
            if self.stamp_verdict("/joint_command", ns, now_ns - self.period_ns, now_ns) != NEW or ns != now_ns:
                return
            if self.held:
                self.command = cmd
            else:
                self.advance(cmd)
            return
        # free-run: keep the newest command stamped at or before the current step
        if self.stamp_verdict("/joint_command", ns, self.command_ns, now_ns) != NEW:
            return
        if ns == now_ns:
            self.cycle_s.append(time.monotonic() - self.last_sent)  # publish of step k -> its command
        self.command, self.command_ns = cmd, ns

    def tick(self) -> None:
        """Free-run: step on the wall clock with the newest command; a step whose own command
        has not arrived is a deadline miss (the newest earlier one is applied). A period of the
        grid from the first step on in which no tick came (the process ran late past it; the
        pacer skips what it missed) counts in periods_skipped, as servo_bridge's skipped cycles."""
        if self.finished.done() or self.held or self.complete:
            return
        if self.command_ns != self.k * self.period_ns:
            self.deadline_misses += 1
        cmd = self.command if self.command is not None else self.last_command
        if cmd is None:
            return  # nothing to hold yet: wait for the first command
        self.grid.tick(time.monotonic())
        self.advance(cmd)

    def advance(self, cmd) -> None:
        if self.k == 0:
            self._run_start = time.monotonic()  # the run's timing starts when step 0 is released
        elif self.lockstep:
            self.cycle_s.append(time.monotonic() - self.last_sent)  # publish of step k -> its command
        self.plant.step(*cmd)
        self.last_command, self.command = cmd, None
        self.k += 1
        if self.complete:
            self._run_end = time.monotonic()
            self.report("ok", "run complete", self.summary(), (self.k - 1) * self.period_ns)
            self.announce_end("run complete", failed=False, ns=(self.k - 1) * self.period_ns)
            self.done_at(self.stop_ns)
            return
        self.publish_step()

    @property
    def complete(self) -> bool:
        return self.steps is not None and self.k >= self.steps

    def summary(self) -> dict:
        """Run statistics; cycle = wall time from publishing step k to receiving its command;
        free-run: deadline_misses (steps whose command came late) and periods_skipped (tick)."""
        cyc = np.array(self.cycle_s) * 1e3
        wall = ((self._run_end or time.monotonic()) - self._run_start) if self._run_start else 0.0
        return {"steps": self.k, "sim_time_s": seconds((self.k - 1) * self.period_ns),
                "wall_time_s": round(wall, 4),
                "real_time_factor": round(seconds((self.k - 1) * self.period_ns) / wall, 4) if wall else None,
                "cycle_p50_ms": round(float(np.percentile(cyc, 50)), 4) if cyc.size else None,
                "cycle_p99_ms": round(float(np.percentile(cyc, 99)), 4) if cyc.size else None,
                "deadline_misses": self.deadline_misses, "periods_skipped": self.grid.skipped,
                "resends": self.resends.total,
                "mode": "lockstep" if self.lockstep else "free-run"}

    def on_finish(self) -> None:
        self.get_logger().info("done: " + json.dumps(self.summary()))


def main(args=None):
    return run(PlantSim, args)


if __name__ == "__main__":
    sys.exit(main())
