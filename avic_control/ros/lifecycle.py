"""Managed (lifecycle) avic nodes, and the client that steps them through lifecycle_msgs' services.

A driver node (servo_bridge, ft_sensor_driver) is an `AvicLifecycleNode`: rclpy.lifecycle's
state machine and its services (/<node>/change_state, /<node>/get_state, ...), with the
transitions as plain methods that raise on failure:

  configure()   unconfigured -> inactive: open the device. A failure is logged and reported on
                /diagnostics with its reason; cleanup() closes what was opened; unconfigured.
  activate()    inactive -> active
  deactivate()  active -> inactive
  cleanup()     inactive -> unconfigured: close the device. Safe in any state (on_error).
Shutdown from any state deactivates and cleans up as needed, then the node ends (`finished`,
exit code 0). Any other failing transition goes to ErrorProcessing: cleanup() (the device
stopped and closed), then unconfigured; finalized only if that fails too.

`autostart` (default true): the node configures and activates itself when built, so a plain
`ros2 run` runs it as before and a failed configure ends the process with the reason. The
scripts set it false and step the nodes with `avic_lifecycle set NODE configure activate` (the
client below, what `ros2 lifecycle set` does on a real install).
"""
from __future__ import annotations

import argparse
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node

from avic_control.ros.node import AvicNode
from avic_control.ros.runtime import NodeError, ParamSpec
from avic_control.topics import PUBLISH_DEPTH

SUCCESS, FAILURE, ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                           TransitionCallbackReturn.ERROR)

AUTOSTART = ParamSpec("autostart", bool, True, "configure and activate at start; false: stay unconfigured "
                      "until stepped through the lifecycle services (lifecycle_msgs/srv/ChangeState)",
                      read_only=True)

TRANSITIONS = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": None}
"""The transitions `avic_lifecycle set` takes by label (shutdown: the one of the current state)."""
SHUTDOWN = {"unconfigured": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
            "inactive": Transition.TRANSITION_INACTIVE_SHUTDOWN,
            "active": Transition.TRANSITION_ACTIVE_SHUTDOWN}


class AvicLifecycleNode(AvicNode, LifecycleNode):
    """An AvicNode with managed states; a subclass implements configure/activate/deactivate/cleanup
    and calls autostart() at the end of its __init__."""

    @classmethod
    def param_specs(cls) -> list[ParamSpec]:
        """AvicNode's, then AUTOSTART."""
        return super().param_specs() + [AUTOSTART]

    def __init__(self, **kw):
        super().__init__(**kw)
        self.failure: str | None = None   # why the last transition failed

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
    does); the reason of a failed transition comes from the node's /diagnostics."""

    def __init__(self, node: Node, executor=None):
        self.node = node
        self.executor = executor or SingleThreadedExecutor(context=node.context)
        if executor is None:
            self.executor.add_node(node)
        self._clients = {}
        self._errors: dict[str, str] = {}
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, PUBLISH_DEPTH)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.level == DiagnosticStatus.ERROR:
                self._errors[status.hardware_id] = status.message

    def _call(self, target: str, srv_type, service: str, request, timeout_s: float):
        key = (target, service)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, f"/{target}/{service}")
        client = self._clients[key]
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise TimeoutError(f"/{target}/{service}: no such service within {timeout_s:g} s")
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout_s)
        if not future.done():
            raise TimeoutError(f"/{target}/{service}: no answer within {timeout_s:g} s")
        return future.result()

    def get(self, target: str, timeout_s: float = 10.0) -> str:
        """The label of the node's current state (unconfigured, inactive, active, finalized, ...)."""
        return self._call(target, GetState, "get_state", GetState.Request(), timeout_s).current_state.label

    def set(self, target: str, transition: str, timeout_s: float = 60.0) -> tuple[bool, str]:
        """Trigger `transition` (a TRANSITIONS label); (success, the node's reason if it failed)."""
        if transition not in TRANSITIONS:
            raise ValueError(f"unknown transition {transition!r} (one of {', '.join(TRANSITIONS)})")
        tid = TRANSITIONS[transition]
        if tid is None:
            state = self.get(target, timeout_s)
            if state not in SHUTDOWN:
                return False, f"no shutdown from {state}"
            tid = SHUTDOWN[state]
        self._errors.pop(target, None)
        request = ChangeState.Request(transition=Transition(id=tid))
        ok = self._call(target, ChangeState, "change_state", request, timeout_s).success
        if ok:
            return True, ""
        self.executor.spin_once(timeout_sec=0.2)   # the node's report of why, published before its answer
        return False, self._errors.get(target, f"not possible from {self.get(target, timeout_s)}")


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
                sys.stderr.write(f"avic_lifecycle: {target}: {transition} failed: {why}\n")
                return 1
            print(f"{target}: {transition}: now {client.get(target, args.timeout)}")
        return 0
    except TimeoutError as exc:
        sys.stderr.write(f"avic_lifecycle: {exc}\n")
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
