"""The servo bridge without ROS: command checks, watchdog, fault latching, the cyclic loop.

`Bridge` is the logic (no I/O, time passed in, so tests are deterministic); `BridgeLoop`
runs it against a drive bus (a `drives.base.DriveBus`: `drives.epos4.Epos4Bus`,
`drives.myrio.MyRioBus`), one cycle per control period, in a thread of its own or (free-run)
from its owner's spin loop (`BridgeLoop.tick`: servo_bridge's, AvicNode.every); the
servo_bridge node and bench/bench_bridge.py wrap `BridgeLoop`.

Bridge states and events are data (`TRANSITIONS`, in the style of canopen's
State402.TRANSITIONTABLE); what the drives are told in each state is `ACTIONS`:

  INIT --start--> ENABLING --all_enabled--> RUNNING --watchdog--> QUICK_STOP
  ENABLING/RUNNING/QUICK_STOP --fault--> FAULT;  ENABLING --enable_timeout--> FAULT
  FAULT/QUICK_STOP --reset--> ENABLING;  any --stop--> STOPPED
  ENABLING/RUNNING/QUICK_STOP/FAULT --deactivate--> DISABLING --stopped--> INIT --start--> ENABLING

DISABLING (servo_bridge's lifecycle deactivate) quick-stops the drives until every one that
answers has reported, in a fresh feedback, being quick-stopped, faulted or disabled and at a
standstill (STANDSTILL x qd_max), then INIT disables them (a drive whose feedback is late is not
taken as stopped: disabling it from OPERATION ENABLED would skip the quick-stop ramp); deactivate clears the latched faults and the command as reset() does, so a
later start enables the drives again and re-arms the watchdog on the first new command.

Faults latch: FAULT and QUICK_STOP are left only by `reset()` (the node's ~/reset); a cause
still present after a reset (a silent drive) faults again on the next cycle. In FAULT every
drive that still answers is quick-stopped (a silent drive stops the others); `stopped()` says
when each drive that is alive has reported, since the latch, that it is.

Per cycle (`step`):
- a fault is any of: a drive not alive (heartbeat / feedback stream lost), feedback missing
  for more than `max_missed_cycles` cycles in a row, a drive reporting FAULT or an unknown
  state, a drive that leaves `enabled` on its own while RUNNING, a new EMCY / drive error,
  a following error above `following_error_rad`, a position jump no joint can make
  (`implausible_factor` x qd_max x the time since the last sample, at least a period: a
  free-run cycle that comes late finds the arm moved on for as long), bus off; and the
  causes BridgeLoop hands in: a lockstep step whose feedback was lost (it cannot be sampled
  again: the emulated plant stepped on the SYNC), a fault another node latched (`fault`);
- the command watchdog: RUNNING with no valid command for `command_timeout_s` -> QUICK_STOP,
  latched as `command watchdog: no command for ...` and why, if `step` is told (`silent`:
  BridgeLoop asks the chain's stamps which node stopped answering, and says so when its own
  cycle came late: the process did not run). It is armed by the first
  command after the drives are enabled (before it, the bridge holds the position where they
  were enabled);
- targets: a command is refused whole if it has the wrong length or a non-finite value;
  each joint is clamped to [q_min, q_max] and rate-limited to qd_max (so a command far from
  the arm, e.g. after a quick stop, is approached at qd_max, never jumped to). Outside
  RUNNING the target is the measured position.
"""
from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from avic_control.realtime import prepare_cycle_thread
from avic_control.timebase import TickGrid, seconds
from avic_hw_bridge.drives.base import DriveBus, DriveFeedback
from avic_hw_bridge.units import JointLimits
from avic_ros.lockstep import Resends, StepAnswers, StepUnanswered, unanswered

STATES = ("INIT", "ENABLING", "RUNNING", "QUICK_STOP", "FAULT", "DISABLING", "STOPPED")
TRANSITIONS = {
    ("INIT", "start"): "ENABLING",
    ("ENABLING", "all_enabled"): "RUNNING",
    ("ENABLING", "fault"): "FAULT",
    ("ENABLING", "enable_timeout"): "FAULT",
    ("RUNNING", "fault"): "FAULT",
    ("RUNNING", "watchdog"): "QUICK_STOP",
    ("QUICK_STOP", "fault"): "FAULT",
    ("QUICK_STOP", "reset"): "ENABLING",
    ("FAULT", "reset"): "ENABLING",
    **{(s, "deactivate"): "DISABLING" for s in ("ENABLING", "RUNNING", "QUICK_STOP", "FAULT")},
    ("DISABLING", "stopped"): "INIT",
    **{(s, "stop"): "STOPPED" for s in STATES},
}
# What the drives are told in each bridge state (a faulted drive is reset only in ENABLING).
ACTIONS = {"INIT": "disable", "ENABLING": "fault_reset", "RUNNING": "run", "QUICK_STOP": "quick_stop",
           "FAULT": "quick_stop", "DISABLING": "quick_stop", "STOPPED": "quick_stop"}
SAFE_DRIVE_STATES = ("quick_stop", "fault", "disabled")
LATCHED_STATES = ("FAULT", "QUICK_STOP")
"""Left only by reset(); the servo_bridge node ends the run in either (end_on_fault)."""
MAX_LATCHED = 16
STANDSTILL = 0.01
"""DISABLING ends when every answering drive moves slower than this fraction of its qd_max."""


SKIPPED_WARN = 0.01
"""Bridge.summary warns when more than this fraction of a free-run's cycles were skipped."""
FAULT_CHECKS = [
    ("command watchdog", "the node it names (its log in the run directory) and the machine's load; "
                         "command_timeout_s is the limit"),
    ("no feedback of step", "the emulated drives' log (drive_emulator.log) and the machine's load"),
    ("following error", "a blocked or overloaded joint, the drive's gains; following_error_rad is the limit"),
    ("overcurrent", "the motor wiring, a blocked joint, the drive's current limit"),
    ("overvoltage", "the supply, and braking energy when the arm decelerates"),
    ("undervoltage", "the power supply and its cabling"),
    ("temperature", "the cooling of the drive and motor, the load of the run"),
    ("position sensor", "the encoder and its cable, counts_per_rev"),
    ("heartbeat", "the drive's power, its CAN cable and termination, its node id; heartbeat_timeout_s"),
    ("silent", "the drive's power, its CAN cable and termination, its node id; heartbeat_timeout_s"),
    ("feedback lost", "the bus load and bit rate (tpdo2_every), the cable, the machine's load"),
    ("bus off", "the CAN wiring and termination, every node on the same bit rate"),
    ("position jump", "the encoder and its cable; counts_per_rev, gear_ratio and directions"),
    ("non-finite position", "the encoder and its cable; counts_per_rev, gear_ratio and directions"),
    ("left operation enabled", "the drive's enable input (STO) and power stage, and its EMCY text"),
    ("unknown state", "the drive profile (profile) and node_ids match the drives on the bus"),
    ("enable timeout", "the drive's power stage and enable input (STO), a fault it still reports; "
                       "enable_timeout_s"),
    ("F/T", "the force/torque sensor: its cable or network (netft_host), its log (ft_sensor_driver)"),
    ("FAULT (", "the drive's EMCY text above and its error history in the drive's manual"),
]
"""What to check for a latched cause: the first (substring, advice) whose substring is in it."""


def fault_check(cause: str) -> str:
    """What to check for a latched fault cause (FAULT_CHECKS); '' when no entry fits."""
    return next((advice for key, advice in FAULT_CHECKS if key in cause), "")


def _kind(cause: str) -> str:
    """A cause without its numbers, the drive kept ('drive 2 feedback lost (21 cycles)' ~ '(22 cycles)')."""
    m = re.match(r"(drive \d+ )?(.*)", cause, re.S)
    return (m.group(1) or "") + re.sub(r"[-+]?\d[\d.]*(e[-+]?\d+)?", "#", m.group(2))


@dataclass
class BridgeConfig:
    limits: list[JointLimits]
    period_ns: int                       # the control period (integer ns)
    command_timeout_s: float = 0.05
    enable_timeout_s: float = 2.0
    max_missed_cycles: int = 20
    following_error_rad: float = 0.1
    implausible_factor: float = 5.0


@dataclass
class CycleOutput:
    targets: list[float]
    velocities: list[float]
    actions: list[str]
    state: str


@dataclass
class Counters:
    commands: int = 0
    rejected: int = 0
    clamped: int = 0
    rate_limited: int = 0
    watchdog: int = 0
    faults: int = 0
    resets: int = 0
    missed_feedback: int = 0
    cycles: int = 0


class Bridge:
    def __init__(self, config: BridgeConfig):
        self.cfg = config
        self.n = len(config.limits)
        self.period_s = seconds(config.period_ns)
        self.state = "INIT"
        self.faults: list[str] = []          # latched causes, cleared by reset()
        self.events: list[tuple[str, str, str]] = []   # (level, message, state) for /diagnostics
        self.counters = Counters()
        self._command = None                 # (q, qd, received)
        self._armed = False
        self._entered = 0.0
        self._targets: list[float] | None = None
        self._missed = [0] * self.n
        self._last_pos: list[float | None] = [None] * self.n
        self._last_pos_t = [0.0] * self.n    # `now` of the cycle that brought _last_pos
        self._seen = [False] * self.n        # a drive is told nothing but 'disable' before its first feedback
        self._halted = [False] * self.n      # DISABLING: reported quick-stopped at a standstill
        self._stopped = [False] * self.n     # latched: reported quick-stopped, faulted or disabled since
        self._alive = [True] * self.n
        self._asked = False                  # a cycle since start(): its SYNC is the next step's to answer

    # --- inputs ------------------------------------------------------------------------
    def start(self, now: float) -> None:
        """INIT -> ENABLING; a command from before (a deactivated run's last) does not arm the watchdog."""
        if self.state == "INIT":
            self._clear()
        self._asked = False
        self._fire("start", now, "enabling the drives")

    def stop(self, now: float) -> None:
        self._fire("stop", now, "stopped")

    def set_command(self, q, qd, now: float) -> bool:
        """A /joint_command (rad, rad/s); False (and counted) if refused."""
        try:
            q = [float(v) for v in q]
            qd = [float(v) for v in qd] if qd is not None and len(qd) else [0.0] * len(q)
        except (TypeError, ValueError):
            self.counters.rejected += 1
            return False
        if len(q) != self.n or len(qd) != self.n or not all(map(math.isfinite, q + qd)):
            self.counters.rejected += 1
            return False
        self.counters.commands += 1
        self._command = (q, qd, now)
        return True

    def reset(self, now: float) -> tuple[bool, str]:
        """~/reset: clear the latched faults and re-enable (FAULT or QUICK_STOP only)."""
        if self.state not in ("FAULT", "QUICK_STOP"):
            return False, f"nothing to reset in state {self.state}"
        cleared = self._clear()
        self.counters.resets += 1
        self._fire("reset", now, f"reset: cleared {cleared}")
        return True, f"cleared: {cleared}"

    def deactivate(self, now: float) -> bool:
        """Quick stop, then disable (DISABLING, then INIT); False in a state it does not apply to."""
        if (self.state, "deactivate") not in TRANSITIONS:
            return False
        latched = self.latched()
        self._clear()
        self._halted = [False] * self.n
        self._fire("deactivate", now, "deactivating: quick stop, then disable" +
                   (f" (cleared {latched})" if latched else ""))
        return True

    def _clear(self) -> str:
        """Forget the latched faults, the command and the missed feedback; what was cleared."""
        cleared = "; ".join(self.faults) or "watchdog"
        self.faults.clear()
        self._command = None
        self._armed = False
        self._missed = [0] * self.n
        return cleared

    # --- the cycle ---------------------------------------------------------------------
    def step(self, now: float, feedback: list[DriveFeedback], drive_faults: list[str] = (),
             silent: Callable[[], str] | None = None) -> CycleOutput:
        """One cycle: supervise `feedback` (this cycle's), then the drive targets and actions.
        silent(): why no command came (asked when the watchdog fires; '' if it cannot tell)."""
        self.counters.cycles += 1
        causes = list(drive_faults)
        for i, fb in enumerate(feedback):
            if fb.fresh:
                self._missed[i] = 0
            elif self._asked:   # the first cycle after start() answers no SYNC: nothing missed
                self._missed[i] += 1
                self.counters.missed_feedback += 1
            causes += self._check_drive(i, fb, now)
        if self.state in ("ENABLING", "RUNNING", "QUICK_STOP") and causes:
            self._latch(causes)
            self.counters.faults += 1
            self._fire("fault", now, "; ".join(causes))
        elif self.state == "FAULT":
            self._latch(causes)
        if self.state == "ENABLING":
            if all(fb.state == "enabled" and fb.fresh for fb in feedback):
                self._targets = [fb.position for fb in feedback]
                self._fire("all_enabled", now, "drives enabled")
            elif now - self._entered > self.cfg.enable_timeout_s:
                states = ", ".join(f"{i + 1}: {fb.detail or fb.state}" for i, fb in enumerate(feedback))
                self.faults.append(f"enable timeout ({states})")
                self._fire("enable_timeout", now, self.faults[-1])
        if self.state == "DISABLING":
            for i, (fb, lim) in enumerate(zip(feedback, self.cfg.limits)):
                self._halted[i] = self._halted[i] or (fb.fresh and fb.state in SAFE_DRIVE_STATES
                                                      and abs(fb.velocity) <= STANDSTILL * lim.qd_max)
            if all(halted or not fb.alive for halted, fb in zip(self._halted, feedback)):
                self._fire("stopped", now, "drives quick-stopped: disabling")
        if self.state == "RUNNING" and self._armed and now - self._command[2] > self.cfg.command_timeout_s:
            self.counters.watchdog += 1
            why = silent() if silent is not None else ""
            self._latch([f"command watchdog: no command for {now - self._command[2]:.3f} s "
                         f"(command_timeout_s {self.cfg.command_timeout_s:g})" + (f": {why}" if why else "")])
            self._fire("watchdog", now, f"{self.faults[-1]}: quick stop")
        for i, fb in enumerate(feedback):
            if fb.fresh:
                self._last_pos[i], self._last_pos_t[i] = fb.position, now
            self._seen[i] = self._seen[i] or fb.fresh
            if self.state in LATCHED_STATES:
                self._stopped[i] = self._stopped[i] or (fb.fresh and fb.state in SAFE_DRIVE_STATES)
            self._alive[i] = fb.alive
        out = self._output(feedback)
        out.actions = [a if seen else "disable" for a, seen in zip(out.actions, self._seen)]
        self._asked = True
        return out

    def _latch(self, causes: list[str]) -> None:
        """Add new causes; one of a kind (numbers aside) per drive, at most MAX_LATCHED."""
        known = {_kind(c) for c in self.faults}
        for cause in causes:
            if _kind(cause) not in known and len(self.faults) < MAX_LATCHED:
                self.faults.append(cause)
                known.add(_kind(cause))

    def _check_drive(self, i: int, fb: DriveFeedback, now: float) -> list[str]:
        name = f"drive {i + 1}"
        out = []
        if not fb.alive:
            out.append(f"{name} silent (heartbeat lost)")
        elif self._missed[i] > self.cfg.max_missed_cycles:
            out.append(f"{name} feedback lost ({self._missed[i]} cycles)")
        if not fb.fresh:
            return out
        if fb.state == "unknown":
            out.append(f"{name} in an unknown state ({fb.detail})")
        elif fb.state == "fault" and self.state in ("RUNNING", "QUICK_STOP"):
            out.append(f"{name} FAULT ({fb.detail})")
        elif self.state == "RUNNING" and fb.state != "enabled":
            out.append(f"{name} left operation enabled ({fb.detail or fb.state})")
        lim = self.cfg.limits[i]
        prev = self._last_pos[i]
        if not math.isfinite(fb.position):
            out.append(f"{name} non-finite position")
        elif prev is not None and abs(fb.position - prev) > self.cfg.implausible_factor * lim.qd_max * \
                max(now - self._last_pos_t[i], self.period_s) + 1e-4:
            out.append(f"{name} implausible position jump {fb.position - prev:+.4f} rad")
        if self.state == "RUNNING" and self._targets is not None and math.isfinite(fb.position) and \
                abs(self._targets[i] - fb.position) > self.cfg.following_error_rad:
            out.append(f"{name} following error {self._targets[i] - fb.position:+.4f} rad "
                       f"(limit {self.cfg.following_error_rad:g})")
        return out

    def _output(self, feedback: list[DriveFeedback]) -> CycleOutput:
        action = ACTIONS[self.state]
        measured = [fb.position if math.isfinite(fb.position) else 0.0 for fb in feedback]
        if self.state != "RUNNING" or self._targets is None:
            if self.state != "RUNNING":
                self._targets = None
            return CycleOutput(measured, [0.0] * self.n, [action] * self.n, self.state)
        if self._command is not None and not self._armed:
            self._armed = True
        targets, velocities = [], []
        for i, lim in enumerate(self.cfg.limits):
            prev = self._targets[i]
            want = self._command[0][i] if self._armed else prev
            q = lim.clamp(want)
            if q != want:
                self.counters.clamped += 1
            step = q - prev
            max_step = lim.qd_max * self.period_s
            if abs(step) > max_step:
                self.counters.rate_limited += 1
                q = prev + math.copysign(max_step, step)
            targets.append(q)
            velocities.append((q - prev) / self.period_s)
        self._targets = targets
        actions = [action] * self.n
        return CycleOutput(list(targets), velocities, actions, self.state)

    def _fire(self, event: str, now: float, message: str) -> None:
        nxt = TRANSITIONS.get((self.state, event))
        if nxt is None:
            return
        level = {"FAULT": "error", "QUICK_STOP": "error", "STOPPED": "warn"}.get(nxt, "ok")
        if nxt in LATCHED_STATES and self.state not in LATCHED_STATES:
            self._stopped = [False] * self.n
        self.state = nxt
        self._entered = now
        self.events.append((level, message, nxt))

    def latched(self) -> str | None:
        """'STATE: causes' while latched (LATCHED_STATES), else None."""
        if self.state not in LATCHED_STATES:
            return None
        return f"{self.state}: {'; '.join(self.faults) or 'command watchdog'}"

    def stopped(self) -> bool:
        """Latched (LATCHED_STATES), and every drive that is alive has reported in a fresh
        feedback since the latch that it is quick-stopped, faulted or disabled (SAFE_DRIVE_STATES):
        the quick stop has reached the drives (a silent drive cannot report it)."""
        return self.state in LATCHED_STATES and not self.unstopped()

    def unstopped(self) -> list[int]:
        """The drives (from 1) that are alive and have not reported a safe state since the latch."""
        return [i + 1 for i, (s, alive) in enumerate(zip(self._stopped, self._alive)) if alive and not s]

    def pop_events(self) -> list[tuple[str, str, str]]:
        out, self.events = self.events, []
        return out

    def summary(self, skipped: int | None = None) -> list[str]:
        """status() for people: one line per state or counter, with what it means, then each
        latched fault with what to check (FAULT_CHECKS), and a line starting 'warning:' when
        more than SKIPPED_WARN of the cycles were skipped.

        :param skipped: the free-run loop's skipped cycles (LoopStats.skipped: periods in which
            no cycle ran); None for lockstep, which has no deadline to miss.
        """
        c = self.counters
        if self.state == "RUNNING":
            state = "RUNNING: the drives followed the commands to the end"
        elif self.state in LATCHED_STATES:
            state = f"{self.state}: a fault latched, the drives were stopped (the causes below)"
        else:
            state = f"{self.state}: the drives were not running at the end"
        lines = [f"state            {state}",
                 f"cycles           {c.cycles} at {1 / self.period_s:g} Hz (one SYNC each, the start-up and the end "
                 "included)"]
        warning = None
        if skipped is None:
            lines.append("skipped cycles   none: lockstep, each cycle waits for the chain's answer (no deadline)")
        else:
            share = skipped / (c.cycles + skipped) if c.cycles + skipped else 0.0
            lines.append(f"skipped cycles   {skipped} of {c.cycles + skipped} ({100 * share:.2f} %): periods in which "
                         "the loop was late and sent no SYNC, deadlines missed (the drives held their last target)")
            if share > SKIPPED_WARN:
                warning = (f"warning: {100 * share:.1f} % of the cycles were skipped (more than "
                           f"{100 * SKIPPED_WARN:g} %): the control loop did not keep its rate; check the machine's "
                           "load, that SCHED_FIFO took effect (the 'real time:' line of the log), or a lower rate")
        lines += [f"missed feedback  {c.missed_feedback} (drive answers to a SYNC not in within its cycle, summed over "
                  f"the drives: no joint state published for that SYNC; {self.cfg.max_missed_cycles + 1} in a row "
                  "from one drive latch a fault)",
                  f"commands         {c.commands} taken, {c.rejected} rejected (bad length or value), "
                  f"{c.clamped} clamped to a joint limit, {c.rate_limited} rate-limited to qd_max",
                  f"watchdog trips   {c.watchdog} (quick stops: no command for command_timeout_s "
                  f"{self.cfg.command_timeout_s:g} s)",
                  f"faults           {c.faults + c.watchdog} latched (the watchdog's included), {c.resets} reset"
                  + (f"; {len(self.faults)} cause(s) below" if self.faults else "")]
        for cause in self.faults:
            lines.append(f"fault            {cause}")
            if fault_check(cause):
                lines.append(f"  check          {fault_check(cause)}")
        if warning:
            lines.append(warning)
        return lines

    def status(self) -> dict:
        c = self.counters
        return {"state": self.state, "faults": "; ".join(self.faults), "commands": c.commands,
                "rejected": c.rejected, "clamped": c.clamped, "rate_limited": c.rate_limited,
                "watchdog": c.watchdog, "fault_count": c.faults, "resets": c.resets,
                "missed_feedback": c.missed_feedback, "cycles": c.cycles}


def safe(bridge: Bridge, feedback: list[DriveFeedback]) -> bool:
    """The safe state after a fault: the bridge latched (FAULT or QUICK_STOP) and every drive
    that answers is quick-stopped, faulted or disabled (a silent drive is not answering)."""
    return bridge.state in LATCHED_STATES and all(
        fb.state in SAFE_DRIVE_STATES for fb in feedback if fb.alive and fb.fresh)


def disabled(bridge: Bridge, feedback: list[DriveFeedback]) -> bool:
    """The end of a deactivate: the bridge back in INIT and every drive that is alive reporting,
    in this cycle's feedback, that it is disabled. A late feedback is no report, so a cycle whose
    feedback is all late never passes the check on nobody's word (the drives may still be in
    QUICK STOP ACTIVE)."""
    return bridge.state == "INIT" and all(fb.fresh and fb.state == "disabled" for fb in feedback if fb.alive)


class HardwareFault(RuntimeError):
    """A latched fault that ended the run (the drives are quick-stopped)."""


@dataclass
class LoopStats:
    """Timing of the cycles (s): cycle = compute + bus time of one cycle, feedback = SYNC to
    all feedback in, command = SYNC to the command answering that SYNC's joint state (the
    chain's whole answer; one that came after a later SYNC is not counted), period = between
    two cycle starts. overruns: the cycles that started late (more than 1.5 periods after
    the last one, or a period after their slot); skipped: the periods of the free-run grid in
    which no cycle ran (a late cycle may skip several; ticks that come late one after another
    fall behind the grid, as the recording's stamps show: series' cycles_skipped)."""

    cycle: list = field(default_factory=list)
    feedback: list = field(default_factory=list)
    command: list = field(default_factory=list)
    period: list = field(default_factory=list)
    overruns: int = 0
    skipped: int = 0
    keep: int = 100_000

    def add(self, name: str, value: float) -> None:
        """Append; the oldest go in chunks of keep/10 (a del from the front per add would move
        the whole list in every cycle once it is full)."""
        values = getattr(self, name)
        values.append(value)
        if len(values) > self.keep + self.keep // 10:
            del values[: len(values) - self.keep]


LOCKSTEP_STATES = ("ENABLING", "RUNNING")
"""Bridge states in which a lockstep cycle waits for the command of the previous step."""


class BridgeLoop:
    """Runs Bridge + a drive bus, one cycle per period: in its own thread (start()), or in
    free-run from the caller's timer (start(thread=False), then tick() every period).

    timing 'free-run': cycles on the monotonic clock, stamps are the wall clock (ns since the
    epoch) at the SYNC. 'lockstep' (emulated drives only): cycle k+1 starts when the command
    stamped like the newest joint state (t_k) has arrived, stamps are k x period from 0, and
    `on_clock` is called with each stamp (the node publishes /clock). While it waits, step k is
    resent every resend_timeout_s; after max_resends resends the loop ends with `failed` a
    lockstep.StepUnanswered naming the silent node (from `answers`, a lockstep.StepAnswers).
    on_state(stamp_ns, q, qd, effort): a joint state sampled at that cycle's SYNC.
    on_event(level, message, values): bridge transitions and EMCYs (for /diagnostics).
    on_sent(): each cycle once its SYNC is out, before the wait for the drives' answer: work
    that must not delay the command but may fill that wait (servo_bridge: the DDS copies for
    other processes, AvicNode.send_deferred).
    steps (lockstep): run steps 0..steps-1 as plant_sim does - the loop ends once the command
    stamped t_{steps-1} has arrived and sets `completed`; None: until stopped.
    gate (lockstep): the loop holds at step 0, resending it, until gate() is true (the recorder
    has received step 0 on every topic, as plant_sim's wait_ready).
    fault(cause): a fault from outside the drives, latched in the next cycle (a lockstep wait
    for the step it leaves unanswered ends at once).
    A lockstep step whose feedback is lost (a frame rejected, a drive silent: wait_feedback
    false) is a fault of the next cycle naming the step, the drive and why (DriveBus.unanswered):
    the drives sampled it and the plant stepped on, so it cannot be asked for again, and a run
    that went on without it would leave a step no topic has.
    Free-run: the thread the cycles run on is prepared by avic_control.realtime (SCHED_FIFO at
    fifo_priority if > 0, memory locked if lock_memory, garbage collected between cycles, a CPU
    latency request of cpu_latency_us held while the cycles run if >= 0), which reports which of
    these took effect through on_event.
    """

    def __init__(self, bridge: Bridge, bus: DriveBus, *, timing: str = "free-run",
                 feedback_timeout_s: float | None = None, on_state=None, on_event=None, on_clock=None, on_sent=None,
                 resend_timeout_s: float = 0.2, max_resends: int = 25, answers: StepAnswers | None = None,
                 steps: int | None = None, gate=None, fifo_priority: int = 0, lock_memory: bool = True,
                 cpu_latency_us: int = -1):
        if timing not in ("free-run", "lockstep"):
            raise ValueError(f"timing must be free-run or lockstep, got {timing!r}")
        self.bridge = bridge
        self.bus = bus
        self.timing = timing
        self.period_ns = bridge.cfg.period_ns
        self.period_s = bridge.period_s
        if feedback_timeout_s is None:   # lockstep has no deadline: wait for slow (emulated) feedback
            # (0.5 s: a loaded 2-core machine stalls the emulator's process for 100s of ms)
            feedback_timeout_s = 0.8 * self.period_s if timing == "free-run" else max(0.8 * self.period_s, 0.5)
        self.feedback_timeout_s = feedback_timeout_s
        self.on_state = on_state or (lambda *a: None)
        self.on_event = on_event or (lambda *a: None)
        self.on_clock = on_clock or (lambda ns: None)
        self.on_sent = on_sent or (lambda: None)
        self.resends = Resends(resend_timeout_s, max_resends)
        self.answers = answers or StepAnswers()
        self.steps = steps if timing == "lockstep" else None
        self.completed = threading.Event()
        self.gate = gate or (lambda: True)
        self.fifo_priority = fifo_priority
        self.lock_memory = lock_memory
        self.cpu_latency_us = cpu_latency_us
        self.stats = LoopStats()
        self.k = 0
        self.stamp_ns = 0
        self._lock = threading.Lock()
        self._cmd = threading.Condition(self._lock)
        self._cmd_stamp = -1
        self._pending_reset = None
        self._faults: list[str] = []               # fault()s and lost lockstep steps: the next cycle latches them
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bridge-loop", daemon=True)
        self._feedback = None
        self._last_state = None
        self._origin_ns = None                     # the stamp of the first joint state (0 in lockstep)
        self._sync_at: dict[int, float] = {}       # stamp -> when its SYNC went out (stats.command)
        self._t_last = 0.0
        self._gap_s = 0.0                          # this cycle's start less the last one's (cycle)
        self._grid: TickGrid | None = None          # free-run ticks: tick()
        self._collector = None                     # free-run: avic_control.realtime.GcBetweenCycles
        self._latency = None                       # free-run: avic_control.realtime.CpuLatency, if asked for
        self.realtime = None                       # free-run: what _prepare took (realtime.RealtimeReport)
        self.failed: BaseException | None = None   # set if the loop died

    def start(self, *, thread: bool = True) -> None:
        """Start cycling (on the heap Hardware collected and froze): in the loop's own thread, or
        (free-run, thread=False) on the thread of whoever calls tick() once a period. Again after
        stop() and disable(): the bridge enables the drives again."""
        if not thread and self.timing != "free-run":
            raise ValueError("lockstep cycles in the loop's own thread")
        self._stop.clear()
        self._t_last = 0.0
        self._grid = None
        self.bridge.start(self.now())
        if thread:
            self._thread = threading.Thread(target=self._run, name="bridge-loop", daemon=True)
            self._thread.start()
        else:
            self.bus.receive_on_cycle(True)
            self._prepare()   # on the thread that ticks, before the first tick: its SYNC on the period grid

    def tick(self) -> None:
        """One free-run cycle now, on the caller's thread: servo_bridge calls it once a period
        from its process's spin loop (AvicNode.every), so that in a composed process the cycle and the chain it feeds run
        on one thread, with no interpreter lock passed back and forth between two. A tick more
        than 1.5 periods after the last counts as an overrun; the periods of the grid from the
        first tick since start() that had no tick count as skipped (the pacer does not make up
        the ticks it missed). An error ends the loop (`failed`)."""
        if self._stop.is_set() or self.failed is not None:
            return
        try:
            self._collector.collect()    # after the last cycle's work and the chain's
            now = time.monotonic()
            if self._t_last and now - self._t_last > 1.5 * self.period_s:
                self.stats.overruns += 1
            if self._grid is None:
                self._grid = TickGrid(self.period_s, self.stats.skipped)
            self.stats.skipped = self._grid.tick(now)
            self.cycle()
        except Exception as exc:  # noqa: BLE001 - reported; the owner stops the drives (close())
            self.failed = exc
            self.on_event("error", f"bridge loop died: {type(exc).__name__}: {exc}", {})

    def _prepare(self) -> None:
        """Real-time practice for the thread that runs the free-run cycles (avic_control.realtime)."""
        self.realtime, self._collector, self._latency = prepare_cycle_thread(self.fifo_priority, self.lock_memory,
                                                                              self.cpu_latency_us)
        self.on_event("ok", self.realtime.line(), {})

    def _release(self) -> None:
        """What _prepare took for the cycles: the collector back, the latency request ended."""
        if self._collector is not None:
            self._collector.close()
            self._collector = None
        if self._latency is not None:
            self._latency.close()
            self._latency = None

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        with self._cmd:
            self._cmd.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if not self._thread.is_alive():
            self._release()
        self.bus.receive_on_cycle(False)

    def disable(self, timeout_s: float = 1.0) -> tuple[bool, str]:
        """After stop(), on the caller's thread, one cycle a period: the bridge's deactivate
        (quick stop, then disable) until it is INIT and every drive that answers is disabled,
        the bus kept; (False, why) if that takes longer than timeout_s."""
        deadline = time.monotonic() + timeout_s
        self.bridge.deactivate(self.now())
        while True:
            fb = self._feedback or self._blank()
            if disabled(self.bridge, fb):
                return True, "drives quick-stopped and disabled"
            if time.monotonic() > deadline:
                states = ", ".join(f"{i + 1}: {f.detail or f.state}" for i, f in enumerate(fb))
                return False, f"drives not disabled after {timeout_s:g} s (bridge {self.bridge.state}; {states})"
            if self.timing == "lockstep":
                self.stamp_ns = self.k * self.period_ns
            self.cycle()
            time.sleep(self.period_s)

    def now(self) -> float:
        """The bridge's time (s): monotonic in free-run, the step's sim time in lockstep."""
        return time.monotonic() if self.timing == "free-run" else self.stamp_ns * 1e-9

    @property
    def published_ns(self) -> int:
        """The stamp of the newest joint state sent to on_state (-1: none yet)."""
        return self._last_state[0] if self._last_state is not None else -1

    @property
    def command_ns(self) -> int:
        """The stamp of the newest command (-1: none yet)."""
        return self._cmd_stamp

    def set_command(self, stamp_ns: int, q, qd) -> None:
        sent = self._sync_at.pop(stamp_ns, None)
        if sent is not None:
            self.stats.add("command", time.monotonic() - sent)
        with self._cmd:
            self.bridge.set_command(q, qd, self.now())
            self._cmd_stamp = max(self._cmd_stamp, stamp_ns)
            self._cmd.notify_all()

    def fault(self, cause: str) -> None:
        """A fault from outside the drives (servo_bridge: a node's latched fault, /run_fault): the
        next cycle latches it as the bridge latches a drive's (FAULT, the drives quick-stopped)."""
        with self._cmd:
            self._faults.append(cause)
            self._cmd.notify_all()

    def reset(self, timeout_s: float = 1.0) -> tuple[bool, str]:
        """Done in the loop thread between two cycles; waits for its answer."""
        done = threading.Event()
        box = {}
        with self._lock:
            self._pending_reset = (done, box)
        if not done.wait(timeout_s):
            return False, "the bridge loop did not answer"
        return box["result"]

    def _run(self) -> None:
        try:
            if self.timing == "free-run":
                self._prepare()
            next_t = time.monotonic()
            while not self._stop.is_set():
                if self._collector is not None:
                    self._collector.collect()      # after the last cycle's work, before the sleep
                if self.timing == "free-run":
                    now = time.monotonic()
                    if now < next_t:
                        time.sleep(next_t - now)
                    elif now - next_t > self.period_s:
                        self.stats.overruns += 1
                        self.stats.skipped += int((now - next_t) // self.period_s)
                        next_t = now
                    next_t += self.period_s
                else:
                    self._wait_lockstep()
                    if self.steps is not None and self.k >= self.steps:
                        self.completed.set()
                        break
                    self.stamp_ns = self.k * self.period_ns
                if self._stop.is_set():
                    break
                self.cycle()
        except StepUnanswered as exc:  # the graph went silent: reported, the owner ends the run
            self.failed = exc
            self.on_event("error", str(exc), {})
        except Exception as exc:  # noqa: BLE001 - reported; the owner stops the drives (close())
            self.failed = exc
            try:
                self.on_event("error", f"bridge loop died: {type(exc).__name__}: {exc}", {})
            finally:
                raise
        finally:
            self._release()

    def _wait_lockstep(self) -> None:
        """Wait for the command stamped like the newest joint state, resending that state; at
        step 0 without a limit until gate(), else StepUnanswered after max_resends resends."""
        if self._last_state is None:
            return
        want = self._last_state[0]
        resends = self.resends
        resends.sent()
        with self._cmd:
            # ENABLING too: the graph answers those steps as well, so every stamp gets its command
            while (not self._stop.is_set() and self.bridge.state in LOCKSTEP_STATES and self._pending_reset is None
                   and not self._faults):
                held = self.k == 1 and not self.gate()
                if self._cmd_stamp >= want and not held:
                    break
                if resends.left_s() <= 0:
                    resends.take(lambda n: unanswered(want // self.period_ns, want, n, resends.timeout_s,
                                                      self.answers), held)   # StepUnanswered when spent
                    self.on_clock(want)  # lost message: resend the step
                    self.on_state(*self._last_state)
                self._cmd.wait(0.01)
        if self.bridge.state not in LOCKSTEP_STATES:
            time.sleep(self.period_s)

    def cycle(self) -> None:
        t0 = time.monotonic()
        self._gap_s = t0 - self._t_last if self._t_last else 0.0   # not the first cycle since start()
        if self._t_last:
            self.stats.add("period", self._gap_s)
        self._t_last = t0
        b = self.bridge
        now = self.now()
        with self._lock:
            pending, self._pending_reset = self._pending_reset, None
            if pending is not None:
                pending[1]["result"] = b.reset(now)
                pending[0].set()
            self.bus.poll()
            feedback = self._feedback or self._blank()
            drive_faults, self._faults = self._faults, []
            for level, text in self.bus.pop_events():
                self.on_event(level, text, {})
            # EMCYs: a drive fault shows in the statusword too; the EMCY adds the cause text.
            if self.bus.bus_off():
                drive_faults.append("CAN bus off")
            out = b.step(now, feedback, drive_faults, self._silent)
        if self.timing == "free-run":   # the SYNC's instant, where the drives sample
            self.stamp_ns = time.time_ns()
        self.bus.send(out.targets, out.velocities, out.actions)
        t_sync = time.monotonic()
        self._sync_at = {self.stamp_ns: t_sync}   # the previous step's command, if it has not come, is late
        self.on_clock(self.stamp_ns)
        # after the SYNC: reported before it, the first cycle's transitions would hold its SYNC
        # after its stamp (bench/RESULTS.md, "Emulated arm: the time of a SYNC")
        for level, message, state in b.pop_events():
            self.on_event(level, message, {**b.status(), **self.bus.diagnostics()})
        self.on_sent()
        # latched: no step to wait for, and stop() must not wait for a silent drive's time-out
        timeout_s = self.feedback_timeout_s if b.state not in LATCHED_STATES else 0.8 * self.period_s
        ok = self.bus.wait_feedback(timeout_s)
        t_fb = time.monotonic()
        self._feedback = self.bus.feedback(t_fb)
        if ok:
            self.stats.add("feedback", t_fb - t_sync)
            fb = self._feedback
            self._last_state = (self.stamp_ns, [f.position for f in fb], [f.velocity for f in fb],
                                [f.effort for f in fb])
            if self._origin_ns is None:
                self._origin_ns = self.stamp_ns
            self.on_state(*self._last_state)
            self.k += 1
        elif self.timing == "lockstep" and self.k > 0:
            if out.state in LOCKSTEP_STATES:   # a step of the run: never left out unnamed
                with self._lock:
                    self._faults += self._lost(timeout_s)
            self.k += 1   # the plant stepped on the SYNC even if its answer was lost
        self.stats.add("cycle", time.monotonic() - t0)

    def _silent(self) -> str:
        """For the command watchdog: the node of the chain that stopped answering after the
        newest command (StepAnswers.quiet_after, from the run's first stamp); in free-run, if
        this cycle came half the watchdog's time or more after the one before, that this
        process did not run meanwhile: the chain's callbacks run on the cycle's thread (or wait
        on this process's subscriptions), so the node named answered late because of it."""
        why = "" if self._cmd_stamp < 0 else self.answers.quiet_after(self._cmd_stamp, self._origin_ns or 0)
        if self.timing == "free-run" and self._gap_s >= self.bridge.cfg.command_timeout_s / 2:
            stall = (f"this cycle came {self._gap_s:.3f} s after the one before: the process did not run "
                     "(the machine's load, or a callback that blocked)")
            why = f"{why}; {stall}" if why else stall
        return why

    def _lost(self, timeout_s: float) -> list[str]:
        """The causes of the lockstep step k whose feedback did not come: each drive that did
        not answer its SYNC, and why, as the drive bus saw it (DriveBus.unanswered)."""
        step = f"step {self.k} ({self.stamp_ns / 1e9:.6f} s)"
        return [f"drive {i + 1} {why}: no feedback of {step}" if why else
                f"drive {i + 1} no feedback of {step} within {timeout_s:g} s"
                for i, why in ((i, self.bus.unanswered(i)) for i, fb in enumerate(self._feedback) if not fb.fresh)]

    def _blank(self) -> list[DriveFeedback]:
        return [DriveFeedback(0.0, 0.0, 0.0, "unknown", False, True) for _ in range(self.bridge.n)]
