"""The drive-bus interface: N joint drives on one bus, as the bridge runs them (pure, no ROS).

What python-can's BusABC is to CAN interfaces, `DriveBus` is to drive profiles: the one
narrow interface `bridge.BridgeLoop` and `hardware.Hardware` use, whatever the protocol
behind it. Each profile is one module implementing it (`drives.epos4.Epos4Bus`, CiA 402
over canopen; `drives.myrio.MyRioBus`, docs/myrio_can_protocol.md), named in
`drives.profiles.DRIVES`: a third drive is one new module and one entry there.

The calls, in order:
  open(cfg, can_bus)            hardware.Hardware, from its DriveConfig and python-can bus
  configure()                   once, before the loop (blocking set-up of the drives)
  per cycle (BridgeLoop.cycle): poll(), pop_events(), bus_off(), [Bridge.step], send(...),
                                wait_feedback(timeout), feedback(now); after a lockstep
                                wait_feedback that failed, unanswered(i) of each drive
  receive_on_cycle(on)          BridgeLoop, around free-run cycling on its caller's thread
  diagnostics()                 with every bridge event and servo_bridge's status report
  close(), then shutdown()      Hardware.close: stop the drives, then release the bus
"""
from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import can

from avic_hw_bridge.udp_can import receive

LOG = logging.getLogger(__name__)


@dataclass
class DriveFeedback:
    """What one drive reported for one cycle, in joint SI units (bridge input)."""

    position: float
    velocity: float
    effort: float
    state: str                  # enabled, quick_stop, fault, disabled, unknown
    fresh: bool                 # updated for the current cycle
    alive: bool                 # heartbeat (or feedback stream) present
    detail: str = ""            # profile-specific: CiA 402 state name, flags, last EMCY


class Reception:
    """Who reads a bus's frames and hands them to `listeners` (callables of a can.Message): a
    receive thread (set-up, between runs), or the cycle's own thread (after `stop_thread`:
    free-run cycling, where `poll` and `wait` read the bus). Then one thread does all of a
    cycle's CAN I/O: a receive thread of its own would take the interpreter lock at every
    frame, so every send and the wake-up for the feedback would wait for it (bench/RESULTS.md,
    "CAN reception on the cycle's thread").
    Frames that come while the cycle does other work wait in the interface's queue for the next
    poll.

    With `on_data` (a canopen Network's notify), the data frames go to on_data(id, data,
    timestamp) alone and the other frames (error, remote) to the listeners, read by
    udp_can.receive (no can.Message for a data frame on the emulated bus); the receive thread
    is then a ReceiveThread. Without, every frame goes to every listener and the thread is
    python-can's Notifier.

    holder: the object whose `notifier` attribute is the running receive thread (a canopen
    Network, whose connect() starts a Notifier, or the drive bus itself); None there while on
    the cycle."""

    NOTIFIER_TIMEOUT_S = 0.1

    def __init__(self, holder, can_bus: can.BusABC, listeners: list, on_data=None):
        self.holder, self.bus, self.listeners, self.on_data = holder, can_bus, listeners, on_data

    @property
    def on_cycle(self) -> bool:
        return self.holder.notifier is None

    def start_thread(self) -> None:
        """A receive thread reads the bus (again)."""
        if self.holder.notifier is None:
            self.holder.notifier = (can.Notifier(self.bus, self.listeners, self.NOTIFIER_TIMEOUT_S)
                                    if self.on_data is None else ReceiveThread(self))

    def stop_thread(self) -> None:
        """The receive thread stops; from here on poll() and wait() read the bus, on the caller's thread."""
        if self.holder.notifier is not None:
            self.holder.notifier.stop()
            self.holder.notifier = None

    def poll(self) -> None:
        """On the cycle: the frames queued since the last read, handed on now."""
        if self.on_cycle:
            self._read(0.0, lambda: False)

    def wait(self, fresh: threading.Event, timeout_s: float) -> bool:
        """True once `fresh` is set (by a listener), reading the bus on the cycle; False after timeout_s."""
        if not self.on_cycle:
            return fresh.wait(timeout_s)
        self._read(timeout_s, fresh.is_set)
        return fresh.is_set()

    def _read(self, timeout_s: float, done) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            if not self.read_once(max(deadline - time.monotonic(), 0.0)):
                return

    def read_once(self, timeout_s: float) -> bool:
        """Hand on what the bus received, waiting at most timeout_s for it; False if nothing came."""
        if self.on_data is not None:
            return receive(self.bus, timeout_s, self.on_data, self._to_listeners)
        msg = self.bus.recv(timeout_s)
        if msg is None:
            return False
        self._to_listeners(msg)
        return True

    def _to_listeners(self, msg: can.Message) -> None:
        for listener in self.listeners:
            listener(msg)


class ReceiveThread:
    """A Reception's receive thread with `on_data`, in python-can's Notifier's place: reads until
    stop(). A datagram that is no frame (can.CanOperationError) is logged and the thread goes
    on; any other error ends it, kept in `exception` (canopen's Network.check raises it at the
    next send, as it does a Notifier's)."""

    def __init__(self, reception: Reception):
        self.reception = reception
        self.exception: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"receive {reception.bus.channel_info}",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.reception.read_once(Reception.NOTIFIER_TIMEOUT_S)
            except can.CanOperationError as exc:
                LOG.warning("CAN reception: %s", exc)
            except Exception as exc:  # noqa: BLE001 - kept for Network.check, as a Notifier keeps it
                self.exception = exc
                LOG.error("CAN reception stopped: %s: %s", type(exc).__name__, exc)
                return

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)


class DriveBus(ABC):
    """N drives on one bus, one exchange per control cycle (see the module docstring)."""

    profile: ClassVar[str]
    """The name servo_bridge's `profile` parameter selects this bus by (drives.profiles)."""
    reception: Reception
    """Who reads the bus; set by the profile once it receives (open or configure)."""

    @classmethod
    @abstractmethod
    def open(cls, cfg, can_bus: can.BusABC) -> DriveBus:
        """The bus of `cfg` (a hardware.DriveConfig: ids, scalings, limits, period and the
        profile's own fields) on the opened `can_bus`, not configured yet. It owns `can_bus`
        from here on: shutdown() releases it."""

    @abstractmethod
    def configure(self) -> None:
        """Set the drives up for cyclic operation (blocking); raises if that fails (EPOS4: a drive
        that does not answer its SDOs or sends no heartbeat)."""

    @abstractmethod
    def send(self, targets_rad, velocities_rad_s, actions) -> None:
        """One cycle: each drive's target (rad), velocity feed-forward (rad/s) and action
        ('run', 'enable', 'quick_stop', 'fault_reset', 'disable': bridge.ACTIONS). Starts the
        exchange whose answers wait_feedback waits for."""

    @abstractmethod
    def wait_feedback(self, timeout_s: float) -> bool:
        """True once every drive has answered this cycle's send; False (counted in
        diagnostics) after timeout_s."""

    @abstractmethod
    def feedback(self, now: float) -> list[DriveFeedback]:
        """Each drive's newest feedback; `now` (time.monotonic()) judges whether it is alive."""

    def unanswered(self, i: int) -> str:
        """After wait_feedback() returned False: why drive i's answer to the last send() is
        missing, as the bus saw it: its frames rejected since (what and why, e.g. 'TPDO1 0x181 of
        3 bytes rejected (6 expected)'), or 'silent (...)' when nothing at all came from it since;
        '' when the bus cannot tell (this default)."""
        return ""

    @staticmethod
    def why_unanswered(rejected: list[str], heard: float | None, sent_at: float, who: str) -> str:
        """unanswered()'s text for a bus that keeps, per drive, the frames it rejected since the
        last send (`rejected`) and when a valid frame of it last came (`heard`, time.monotonic();
        None: never): those frames, else 'silent (nothing from WHO for ... s)' when none came
        since `sent_at`, else ''."""
        if rejected:
            return "; ".join(dict.fromkeys(rejected))
        if heard is None or heard < sent_at:
            return f"silent (nothing from {who} for {time.monotonic() - (heard or sent_at):.2f} s)"
        return ""

    @abstractmethod
    def pop_events(self) -> list[tuple[str, str]]:
        """(level, text) of each drive report since the last call (EMCYs, fault flags and
        codes): level 'error' for a fault, 'ok' for a report that a fault is gone."""

    @abstractmethod
    def bus_off(self) -> bool:
        """True while the CAN interface reports bus off."""

    @abstractmethod
    def diagnostics(self) -> dict:
        """Counters for /diagnostics: rejected frames, error frames, late feedback, ..."""

    @abstractmethod
    def close(self) -> None:
        """Stop the drives (quick stop, then power off) and end the cyclic exchange."""

    def receive_on_cycle(self, on: bool) -> None:
        """on: the caller's thread (the free-run cycle) reads the bus from here on, in poll() and
        wait_feedback(); off: a receive thread again (Reception)."""
        self.reception.stop_thread() if on else self.reception.start_thread()

    def poll(self) -> None:
        """Hand on the frames that came since the last cycle (on the cycle's thread; else nothing)."""
        self.reception.poll()

    @abstractmethod
    def shutdown(self) -> None:
        """Release the python-can bus given to open() (after close())."""


def can_bus_off(can_bus: can.BusABC) -> bool:
    """True when the interface reports bus off (python-can BusState.ERROR); False when it
    cannot tell."""
    try:
        return can_bus.state == can.BusState.ERROR
    except (AttributeError, NotImplementedError):
        return False
