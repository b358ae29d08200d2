"""Managed (lifecycle) avic nodes, and the client that steps them through lifecycle_msgs' services.

A driver node (servo_bridge, ft_sensor_driver) is an `AvicLifecycleNode`: rclpy.lifecycle's
state machine and its services (/<node>/change_state, /<node>/get_state, ...), with the
transitions as plain methods that raise on failure:

  configure()   unconfigured -> inactive: open the device. A failure is logged and reported on
                /diagnostics with its reason; cleanup() closes what was opened; unconfigured.
  activate()    inactive -> active
  deactivate()  active -> inactive
  cleanup()     inactive -> unconfigured: close the device. Safe in any state (on_error).
Shutdown from unconfigured, inactive or active deactivates and cleans up as needed, then the
node ends (`finished`, exit code 0). Any other failing transition goes to ErrorProcessing:
cleanup() (the device stopped and closed), then unconfigured; finalized only if that fails too.
A transition the current state does not have (activate while active, anything once finalized)
is refused, as rclcpp does: ChangeState answers success=false, trigger_*() returns FAILURE, the
node logs and reports on /diagnostics one line `activate refused: not a transition from active
(valid: deactivate, shutdown)` and stays where it is (rclpy_workarounds.refusal: rclpy raises instead).

`autostart` (default true): the node configures and activates itself when built, so a plain
`ros2 run` runs it as before and a failed configure ends the process with the reason. The
scripts set it false and step the nodes with `avic_lifecycle set NODE configure activate` (the
client below, what `ros2 lifecycle set` does on a real install).
"""
from __future__ import annotations

import argparse
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node

from avic_ros.node import AvicNode
from avic_ros.rclpy_workarounds import answer_refusals_first, refusal
from avic_ros.runtime import NodeError, ParamSpec
from avic_ros.topics import PUBLISH_DEPTH

SUCCESS, FAILURE, ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                           TransitionCallbackReturn.ERROR)

AUTOSTART = ParamSpec("autostart", bool, True, "configure and activate at start; false: stay unconfigured "
                      "until stepped through the lifecycle services (lifecycle_msgs/srv/ChangeState)",
                      read_only=True)

TRANSITIONS = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": None}
"""The transitions `avic_lifecycle set` takes, and their ids (each is sent by its label: the
node takes the one of its state, for shutdown one per state, SHUTDOWN)."""
SHUTDOWN = {"unconfigured": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
            "inactive": Transition.TRANSITION_INACTIVE_SHUTDOWN,
            "active": Transition.TRANSITION_ACTIVE_SHUTDOWN}
"""The id of the shutdown transition out of each primary state."""
REASON_S = 5.0
"""How long LifecycleClient waits for a node's reason on /diagnostics after success=false."""
GET_RESEND_S = 2.0
"""How long LifecycleClient waits for a get_state answer before it asks again (rclpy_workarounds)."""


def transition_name(transition: int | str) -> str:
    """A transition as a line names it: its label, the primary ones' ids by theirs."""
    if isinstance(transition, str):
        return transition
    names = {tid: label for label, tid in TRANSITIONS.items() if tid is not None}
    names.update({tid: f"shutdown (from {state})" for state, tid in SHUTDOWN.items()})
    return names.get(transition, f"transition {transition}")


class AvicLifecycleNode(AvicNode, LifecycleNode):
    """An AvicNode with managed states; a subclass implements configure/activate/deactivate/cleanup
    and calls autostart() at the end of its __init__."""

    @classmethod
    def param_specs(cls) -> list[ParamSpec]:
        """AvicNode's, then AUTOSTART."""
        return super().param_specs() + [AUTOSTART]

    def __init__(self, **kw):
        super().__init__(**kw)
        self.failure: str | None = None   # why the last transition failed or was refused
        answer_refusals_first(self, self._refused)

    def autostart(self) -> None:
        """Configure and activate now if `autostart`; NodeError with the reason if either fails."""
        if self.params["autostart"]:
            for trigger in (self.trigger_configure, self.trigger_activate):
                if trigger() != SUCCESS:
                    raise NodeError(self.failure or "lifecycle transition failed")

    def configure(self) -> None:
        """unconfigured -> inactive: open the device."""

    def activate(self) -> None:
        """inactive -> active."""

    def deactivate(self) -> None:
        """active -> inactive."""

    def cleanup(self) -> None:
        """-> unconfigured: close the device, whatever state it is in."""

    def release(self) -> None:
        """cleanup(): the device stopped and closed at the end of the process, in any state."""
        self.cleanup()

    # --- rclpy.lifecycle's triggers, each refused if the current state lacks it (`refusal`) ---
    def trigger_configure(self):
        return self._trigger("configure", super().trigger_configure)

    def trigger_activate(self):
        return self._trigger("activate", super().trigger_activate)

    def trigger_deactivate(self):
        return self._trigger("deactivate", super().trigger_deactivate)

    def trigger_cleanup(self):
        return self._trigger("cleanup", super().trigger_cleanup)

    def trigger_shutdown(self):
        return self._trigger("shutdown", super().trigger_shutdown)

    def _trigger(self, transition: str, trigger) -> TransitionCallbackReturn:
        return FAILURE if self._refused(transition) else trigger()

    def _refused(self, transition: int | str) -> bool:
        """True if the current state lacks `transition` (an id or a label): refused, the reason
        logged, reported on /diagnostics and kept in `failure`; the state unchanged."""
        state = self._state_machine.current_state[1]
        why = refusal(state, self._state_machine.available_transitions, transition)
        if why is None:
            return False
        name = transition_name(transition)
        self.failure = f"{name} refused: {why}"
        self.get_logger().warn(self.failure)
        self.report("warn", self.failure, {"transition": name, "refused": why, "state": state})
        return True

    # --- rclpy.lifecycle's callbacks ------------------------------------------------------
    def on_configure(self, state):
        if self._call("configure", self.configure) == SUCCESS:
            return SUCCESS
        self._call("cleanup after the failed configure", self.cleanup)
        return FAILURE

    def on_activate(self, state):
        return self._call("activate", self.activate)

    def on_deactivate(self, state):
        return self._call("deactivate", self.deactivate)

    def on_cleanup(self, state):
        return self._call("cleanup", self.cleanup)

    def on_shutdown(self, state):
        def shut_down():
            if state.label == "active":
                self.deactivate()
            self.cleanup()
        verdict = self._call("shutdown", shut_down)
        if verdict == SUCCESS and not self.finished.done():
            self.finished.set_result(0)
        return verdict

    def on_error(self, state):
        return self._call("error processing (cleanup)", self.cleanup)

    def _call(self, name: str, transition) -> TransitionCallbackReturn:
        """transition() -> SUCCESS, reported; an exception -> ERROR, its reason logged and reported."""
        try:
            transition()
        except Exception as exc:  # noqa: BLE001 - rclpy would swallow it unlogged
            self.failure = f"{name} failed: {type(exc).__name__}: {exc}"
            self.get_logger().error(self.failure)
            self.report("error", self.failure, {"transition": name})
            return ERROR
        self.report("ok", f"lifecycle: {name} done", {"transition": name})
        return SUCCESS


class LifecycleClient:
    """Steps managed nodes through their lifecycle services from `node` (what `ros2 lifecycle`
    does); the reason of a failed or refused transition comes from the node's /diagnostics."""

    def __init__(self, node: Node, executor=None):
        self.node = node
        self.executor = executor or SingleThreadedExecutor(context=node.context)
        if executor is None:
            self.executor.add_node(node)
        self._clients = {}
        self._answered: set[str] = set()   # targets that answered a get_state of these clients
        self._errors: dict[str, str] = {}
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, PUBLISH_DEPTH)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:   # AvicLifecycleNode's reports of a transition carry its name
            if status.level != DiagnosticStatus.OK and any(kv.key == "transition" for kv in status.values):
                self._errors[status.hardware_id] = status.message

    def _spin_until(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return done()

    def _reports_seen(self, target: str) -> bool:
        """True once the target's /diagnostics publisher is discovered (the reason's way here)."""
        return any(f"{info.node_namespace.rstrip('/')}/{info.node_name}".lstrip("/") == target
                   for info in self.node.get_publishers_info_by_topic("/diagnostics"))

    def _client(self, target: str, service: str):
        """The target's client of `service`; both of its clients are made at its first call, so
        that a get_state answered (the server has matched our response reader) vouches for both."""
        if (target, service) not in self._clients:
            for name, srv_type in (("get_state", GetState), ("change_state", ChangeState)):
                self._clients[(target, name)] = self.node.create_client(srv_type, f"/{target}/{name}")
        return self._clients[(target, service)]

    def _call(self, target: str, service: str, request, timeout_s: float, resend_s: float | None = None):
        """The target's answer to `request`; an idempotent request is sent again every resend_s
        while unanswered (rclpy_workarounds: a response sent before the server matched our reader)."""
        client = self._client(target, service)
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise TimeoutError(f"/{target}/{service}: no such service within {timeout_s:g} s")
        deadline = time.monotonic() + timeout_s
        while True:
            future = client.call_async(request)
            left = deadline - time.monotonic()
            self.executor.spin_until_future_complete(future, timeout_sec=max(0.0, min(left, resend_s or left)))
            if future.done():
                return future.result()
            client.remove_pending_request(future)
            if time.monotonic() >= deadline:
                raise TimeoutError(f"/{target}/{service}: no answer within {timeout_s:g} s")

    def get(self, target: str, timeout_s: float = 10.0) -> str:
        """The label of the node's current state (unconfigured, inactive, active, finalized, ...)."""
        label = self._call(target, "get_state", GetState.Request(), timeout_s, GET_RESEND_S).current_state.label
        self._answered.add(target)
        return label

    def set(self, target: str, transition: str, timeout_s: float = 60.0) -> tuple[bool, str]:
        """Trigger `transition` (a TRANSITIONS label); (True, "") if done, else (False, the node's
        line on why: `activate refused: not a transition from active (...)`, `configure failed: ...`)."""
        if transition not in TRANSITIONS:
            raise ValueError(f"unknown transition {transition!r} (one of {', '.join(TRANSITIONS)})")
        self._spin_until(lambda: self._reports_seen(target), REASON_S)
        if target not in self._answered:   # once answered, the target has matched both response readers
            self.get(target, timeout_s)
        self._errors.pop(target, None)
        request = ChangeState.Request(transition=Transition(label=transition))
        if self._call(target, "change_state", request, timeout_s).success:
            return True, ""
        # the node's report of why, published before its answer, may come after it
        if self._spin_until(lambda: target in self._errors, REASON_S):
            return False, self._errors[target]
        return False, (f"{transition} not done (now {self.get(target, timeout_s)}); "
                       f"no reason on /diagnostics within {REASON_S:g} s")


def main(argv=None) -> int:
    """avic_lifecycle set NODE TRANSITION... | get NODE: one exit code, a line per transition."""
    parser = argparse.ArgumentParser(prog="avic_lifecycle", description="Step managed avic nodes through their "
                                     "lifecycle services (as `ros2 lifecycle set/get`).")
    sub = parser.add_subparsers(dest="command", required=True)
    set_p = sub.add_parser("set", help="trigger transitions in turn, stop at the first that fails")
    set_p.add_argument("node")
    set_p.add_argument("transitions", nargs="+", choices=tuple(TRANSITIONS))
    get_p = sub.add_parser("get", help="print the current state")
    get_p.add_argument("node")
    for p in (set_p, get_p):
        p.add_argument("--timeout", type=float, default=60.0, help="per service call (s)")
    args = parser.parse_args(argv)
    target = args.node.lstrip("/")
    rclpy.init()
    node = rclpy.create_node("avic_lifecycle")
    try:
        client = LifecycleClient(node)
        if args.command == "get":
            print(client.get(target, args.timeout))
            return 0
        for transition in args.transitions:
            ok, why = client.set(target, transition, args.timeout)
            if not ok:
                sys.stderr.write(f"avic_lifecycle: {target}: {why}\n")
                return 1
            state = "finalized" if transition == "shutdown" else client.get(target, args.timeout)  # it has ended
            print(f"{target}: {transition}: now {state}")
        return 0
    except TimeoutError as exc:
        sys.stderr.write(f"avic_lifecycle: {exc}\n")
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
