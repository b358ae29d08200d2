"""The shared runtime of every avic node: start-up, parameters, spinning and clean shutdown.

A node module's `main()` is one line::

    def main(args=None):
        return run(ImpedanceControllerNode, args)

`run` spins the node on `rclpy.experimental.EventsExecutor` (several times faster round trips
than SingleThreadedExecutor's: bench/RESULTS.md, "Executor round trip"), in slices of `poll_s`
with SIGINT and SIGTERM handlers of its own (rclpy's are not installed): with rclpy 7.1.6 that
executor neither fires timers in a spin without a timeout nor wakes for rclpy's handlers
(rclpy_workarounds, where every rclpy and Fast DDS work-around is, with its test).
`spin_nodes` is made of one piece per concern: the signals (rclpy_workarounds.stop_signals),
the executor (spin_until, start_timer_thread; the process's paced cycles, pacer.PACER, called
in its loop), the watchdog (`verdict` on a node that failed or a callback that raised,
`watch_stacks` and `stack_deadline` for one that is stuck) and the end (`_end`, teardown.py).

A node stops:
- on SIGINT or SIGTERM (exit code 0; `stop_signal()` names it, e.g. for the recorder's end record);
- on KeyboardInterrupt or ExternalShutdownException (another thread or a handler called
  rclpy.shutdown) (exit code 0);
- when it asks to: it may have an attribute `finished`, an `rclpy.task.Future` (result None or
  an int exit code; an exception there is a failure, exit code 1) or a `threading.Event`.
  Complete it from a callback of the node; it is seen within `poll_s` (callbacks already
  queued may still run);
- on an exception raised by a callback (printed, exit code 1).
If the node cannot be built, `run` prints one line `<prog>: error: <reason>` on stderr and
returns 2 for an invalid parameter (`ParameterError`) or an unknown ROS argument, 1 for any
other error.

SIGUSR1 prints the Python stack of every thread on stderr (faulthandler) and the node goes on:
what a supervisor sends before SIGKILL to a node that did not stop, so its log says where it
was stuck (scripts/graph.sh and the tests' RosProcessGroup do).

The end of a process, after the spin (teardown.py): the node's publishers wait,
`delivery_timeout_s` in all, until every reliable subscriber acknowledged what they sent (a
subscriber that stalled, a loaded recorder, gets the transport's repairs before the writers are
gone); then every node releases what it holds outside ROS (`teardown.Releasing`: the recording
closed, the drives stopped, the bus closed), within `cleanup_timeout_s` - a release stuck longer
(native code with the GIL held, deaf to SIGTERM) ends the process with exit code 1 and every
thread's stack on stderr (faulthandler's watchdog thread needs no GIL). The exit code is then
final: the DDS tear-down (executor, nodes, context) runs under a deadline of
`teardown.DDS_TEARDOWN_S` that ends the process with that same code, and so does the
interpreter's own exit after it past `teardown.INTERPRETER_EXIT_S`: a run's result never
depends on Fast DDS's exit.

Parameters: `declare_parameters(node, specs, on_change=...)` declares typed parameters whose
descriptor carries the description and, for numbers, the FloatingPointRange/IntegerRange
(so `ros2 param describe` shows them), validates every start value (raises ParameterError,
a ValueError naming the parameter and the value) and refuses invalid runtime changes with
the reason in SetParametersResult. A start value for a parameter the node does not declare
is refused too (ParameterError, with the closest declared name): every parameter a params file
(or `-p`) addresses to the node, in a section of its name or in a wildcard one (`/**:`, `/*:`),
must be one of its specs or one of ROS's own (UNDECLARED_ALLOWED: what rclpy declares by itself,
use_sim_time and start_type_description_service, and `qos_overrides.*`). A wildcard section
therefore holds what every node declares (AvicNode's COMMON: scenario, rate_hz, set,
stop_after_s; use_sim_time), and a node's own parameters go in its own section.

Command line: ros2 run's convention. The arguments before `--ros-args` (and after a `--` that
ends the ROS ones) are the program's, the rest rcl's. `-h`/`--help` among the program's makes
`run` print `node_help` (the usage, the node's module docstring's first paragraph, its
parameters from the specs it validates with) and return 0 before rclpy is initialised: no
participant, no device, no file. `--ros-args --help` is rcl's to judge, and rcl has no such
argument: an unknown ROS argument, refused with one line and exit code 2 like any other.
"""
from __future__ import annotations

import contextlib
import difflib
import faulthandler
import inspect
import math
import signal
import sys
import textwrap
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from avic_ros import teardown
from avic_ros.pacer import PACER
from avic_ros.rclpy_workarounds import (UnknownROSArgsError, quick_log_callers, spin_until, start_timer_thread,
                                       stop_signals)

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_PARAMETER = 2
DELIVERY_TIMEOUT_S = 2.0  # the publishers' wait for acknowledgements at the end (run); ~0.05 s when all is well
CLEANUP_TIMEOUT_S = 10.0  # the nodes' release after the spin takes < 0.5 s; past this the process ends (run)

_PYTHON_TYPES = {
    bool: Parameter.Type.BOOL,
    int: Parameter.Type.INTEGER,
    float: Parameter.Type.DOUBLE,
    str: Parameter.Type.STRING,
}
_ARRAY_TYPES = {
    Parameter.Type.BOOL_ARRAY: bool,
    Parameter.Type.INTEGER_ARRAY: int,
    Parameter.Type.DOUBLE_ARRAY: float,
    Parameter.Type.STRING_ARRAY: str,
}
_TYPE_WORDS = {
    Parameter.Type.BOOL: "a bool",
    Parameter.Type.INTEGER: "an integer",
    Parameter.Type.DOUBLE: "a double",
    Parameter.Type.STRING: "a string",
    Parameter.Type.BOOL_ARRAY: "a list of bools",
    Parameter.Type.INTEGER_ARRAY: "a list of integers",
    Parameter.Type.DOUBLE_ARRAY: "a list of doubles",
    Parameter.Type.STRING_ARRAY: "a list of strings",
}
_stop = None   # the StopRequest of the process's current run (spin_nodes), for stop_signal
_REL_TOL = 1e-6  # rclpy's Node.PARAM_REL_TOL: range edges within it are accepted
HELP_FLAGS = ("-h", "--help")
UNDECLARED_ALLOWED = ("qos_overrides.",)
"""Name prefixes of ROS's own parameters that a node may get without declaring them (rclpy declares
qos_overrides.* only for the publishers and subscriptions created with QoSOverridingOptions);
what rclpy declares in Node.__init__ (use_sim_time, start_type_description_service) is allowed too."""


class ParameterError(ValueError):
    """An invalid parameter value: names the parameter, the value and the reason."""

    def __init__(self, name: str, value: Any, reason: str, node: str | None = None) -> None:
        super().__init__(f"{node + ': ' if node else ''}invalid parameter '{name}' = {value!r}: {reason}")
        self.name = name
        self.value = value
        self.reason = reason
        self.node = node


class NodeError(RuntimeError):
    """A node could not be built; the message names it (spin_nodes prints it as it is)."""


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter.

    type: float, int, bool, str, or a `Parameter.Type` (e.g. `Parameter.Type.DOUBLE_ARRAY`).
    range: inclusive (low, high) for numbers; for arrays it bounds every element. Scalars get
        it as FloatingPointRange/IntegerRange in the descriptor (rclpy enforces it too).
    step: the range's step (0: continuous), as in the ROS descriptor.
    choices: the allowed values (listed in the descriptor's additional_constraints).
    validator: value -> None if fine, else a reason (str) or False; may raise ValueError.
    read_only: set at start only.
    """

    name: str
    type: type | Parameter.Type
    default: Any
    description: str
    range: tuple[float, float] | None = None
    step: float = 0.0
    choices: Sequence[Any] | None = None
    validator: Callable[[Any], str | bool | None] | None = None
    read_only: bool = False

    def __post_init__(self) -> None:
        if self.range is not None and not self.range[0] <= self.range[1]:
            raise ValueError(f"parameter '{self.name}': range {self.range} needs low <= high")
        if self.range is not None and self.ptype not in (
                Parameter.Type.INTEGER, Parameter.Type.DOUBLE,
                Parameter.Type.INTEGER_ARRAY, Parameter.Type.DOUBLE_ARRAY):
            raise ValueError(f"parameter '{self.name}': a range needs a numeric type")
        reason = self.check(self.default)
        if reason is not None:
            raise ValueError(f"parameter '{self.name}': default {self.default!r} is invalid: {reason}")

    @property
    def ptype(self) -> Parameter.Type:
        if isinstance(self.type, Parameter.Type):
            return self.type
        try:
            return _PYTHON_TYPES[self.type]
        except KeyError:
            raise ValueError(f"parameter '{self.name}': unsupported type {self.type!r}") from None

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, type=self.ptype.value,
                                description=self.description, read_only=self.read_only)
        constraints = self.constraints()
        if self.range is not None:
            lo, hi = self.range
            if self.ptype == Parameter.Type.DOUBLE:
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(lo), to_value=float(hi), step=float(self.step))]
                constraints = constraints[1:]   # the range, said by the descriptor's field
            elif self.ptype == Parameter.Type.INTEGER:
                d.integer_range = [IntegerRange(
                    from_value=int(lo), to_value=int(hi), step=int(self.step))]
                constraints = constraints[1:]
        d.additional_constraints = "; ".join(constraints)
        return d

    def constraints(self) -> list[str]:
        """What a value must be beyond its type, in words: the range first (if any), the choices,
        the first line of the validator's docstring."""
        texts = []
        if self.range is not None:
            lo, hi = self.range
            where = "every element in" if self.ptype in _ARRAY_TYPES else "in"
            texts.append(f"{where} [{lo}, {hi}]" + (f" in steps of {self.step}" if self.step else ""))
        if self.choices is not None:
            texts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.validator is not None and self.validator.__doc__:
            texts.append(self.validator.__doc__.strip().splitlines()[0])
        return texts

    def help(self) -> str:
        """Two lines for --help: name, type, default (as a params file writes it), constraints,
        read-only; then the description."""
        head = [f"{self.ptype.name.lower()}", f"default {_yaml_value(self.default)}", *self.constraints()]
        if self.read_only:
            head.append("read-only")
        body = textwrap.fill(" ".join(self.description.split()), width=100, initial_indent=" " * 6,
                             subsequent_indent=" " * 6)
        return f"  {self.name}: {', '.join(head)}\n{body}"

    def check(self, value: Any) -> str | None:
        """None if `value` is valid for this parameter, else the reason."""
        ptype = self.ptype
        reason = _check_type(ptype, value)
        if reason is not None:
            return reason
        if self.range is not None:
            items = list(value) if ptype in _ARRAY_TYPES else [value]
            for item in items:
                reason = _check_range(item, self.range, self.step)
                if reason is not None:
                    return reason if ptype not in _ARRAY_TYPES else f"element {item!r}: {reason}"
        if self.choices is not None and value not in self.choices:
            return "must be one of " + ", ".join(repr(c) for c in self.choices)
        if self.validator is not None:
            try:
                verdict = self.validator(value)
            except ValueError as exc:
                return str(exc)
            if verdict is False:
                return "rejected by its validator"
            if isinstance(verdict, str) and verdict:
                return verdict
        return None


def _check_type(ptype: Parameter.Type, value: Any) -> str | None:
    try:
        actual = Parameter.Type.from_parameter_value(value)
    except TypeError:
        return f"expected {_TYPE_WORDS.get(ptype, ptype.name)}"
    if actual == ptype:
        return None
    if ptype in _ARRAY_TYPES and isinstance(value, (list, tuple)) and not value:
        return None  # an empty list fits any array type
    if ptype == Parameter.Type.DOUBLE and actual == Parameter.Type.INTEGER:
        return f"expected a double, got the integer {value} (write {value}.0)"
    return f"expected {_TYPE_WORDS.get(ptype, ptype.name)}, got {_TYPE_WORDS.get(actual, actual.name)}"


def _check_range(value: float, bounds: tuple[float, float], step: float) -> str | None:
    lo, hi = bounds
    if isinstance(value, float) and math.isnan(value):
        return f"must be in [{lo}, {hi}], got NaN"
    on_edge = math.isclose(value, lo, rel_tol=_REL_TOL) or math.isclose(value, hi, rel_tol=_REL_TOL)
    if not on_edge and not lo <= value <= hi:
        return f"must be in [{lo}, {hi}]"
    if step and not on_edge:
        n = round((value - lo) / step)
        if not math.isclose(lo + n * step, value, rel_tol=_REL_TOL):
            return f"must be {lo} + k * {step}"
    return None


def _yaml_value(value: Any) -> str:
    """A parameter value as a params file (YAML flow style) or `-p NAME:=VALUE` writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(item) for item in value) + "]"
    return repr(value)


def _plain(value: Any) -> Any:
    """rclpy gives arrays as array.array or tuples: hand lists to the node."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return list(value)
    return value


def declare_parameters(node: Node, specs: Iterable[ParamSpec],
                       on_change: Callable[[dict[str, Any]], str | None] | None = None,
                       ) -> dict[str, Any]:
    """Declare, validate and watch the parameters of `node`; return their values.

    Every start value (default or `--ros-args -p name:=value` override) is checked against
    its spec; the first invalid one raises ParameterError. So does an override of a parameter
    that is neither in `specs` nor ROS's own (UNDECLARED_ALLOWED, module doc): `specs` are all the
    node's parameters. The returned dict is kept up to date after each accepted runtime change.

    Runtime changes (`ros2 param set`, a parameter client) of these parameters are checked
    against their specs and refused with the reason; then `on_change({name: new_value})` is
    called, which may refuse the change by returning a reason or raising ValueError (e.g. a
    combination of values that is invalid), or apply it and return None. rclpy itself refuses
    values outside a scalar's range, and read-only parameters, before either check.
    """
    specs = list(specs)
    by_name = {spec.name: spec for spec in specs}
    if len(by_name) != len(specs):
        raise ValueError("duplicate parameter names in specs")
    # rclpy keeps the command-line overrides in this (private) dict: every parameter addressed to
    # this node, by its name or by a wildcard; read to refuse the undeclared ones and to report an
    # offending value in our own words (rclpy's own check still runs below).
    overrides: Mapping[str, Parameter] = getattr(node, "_parameter_overrides", {})
    _refuse_undeclared(node, overrides, by_name)
    values: dict[str, Any] = {}
    for spec in specs:
        start = overrides[spec.name].value if spec.name in overrides else spec.default
        reason = spec.check(_plain(start))
        if reason is not None:
            raise ParameterError(spec.name, _plain(start), reason)
        try:
            if spec.ptype in _ARRAY_TYPES and not spec.default:
                # rclpy cannot infer an array's type from []: declare by type, then set []
                parameter = node.declare_parameter(spec.name, spec.ptype, spec.descriptor())
                if parameter.type_ == Parameter.Type.NOT_SET:
                    node.set_parameters([Parameter(spec.name, spec.ptype, [])])
                    parameter = node.get_parameter(spec.name)
            else:
                parameter = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ParameterError(spec.name, _plain(start), str(exc)) from exc
        values[spec.name] = _plain(parameter.value)

    def validate(parameters: list[Parameter]) -> SetParametersResult:
        changed = {}
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            if spec is None:
                continue
            value = _plain(parameter.value)
            reason = spec.check(value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=f"{spec.name} = {value!r}: {reason}")
            changed[spec.name] = value
        if changed and on_change is not None:
            try:
                verdict = on_change(changed)
            except ValueError as exc:
                verdict = str(exc) or "refused"
            if verdict:
                return SetParametersResult(successful=False, reason=str(verdict))
        return SetParametersResult(successful=True)

    def remember(parameters: list[Parameter]) -> None:
        for parameter in parameters:
            if parameter.name in by_name:
                values[parameter.name] = _plain(parameter.value)

    node.add_on_set_parameters_callback(validate)
    node.add_post_set_parameters_callback(remember)
    return values


def _refuse_undeclared(node: Node, overrides: Mapping[str, Parameter], by_name: Mapping[str, ParamSpec]) -> None:
    """ParameterError for the first override that is neither in `by_name` nor ROS's own (declared
    by rclpy already, or under UNDECLARED_ALLOWED), with the closest declared name; the others named too."""
    unknown = [name for name in overrides
               if name not in by_name and not node.has_parameter(name) and not name.startswith(UNDECLARED_ALLOWED)]
    if not unknown:
        return

    def guess(name: str) -> str:
        close = difflib.get_close_matches(name, list(by_name), n=1)
        return f" (did you mean '{close[0]}'?)" if close else ""

    first = unknown[0]
    reason = "not a parameter of this node" + guess(first)
    reason += "".join(f"; nor is '{name}'{guess(name)}" for name in unknown[1:])
    raise ParameterError(first, _plain(overrides[first].value), reason + "; --help lists them", node=node.get_name())


def wait_for_subscribers(node: Node, publisher, count: int = 1, timeout_s: float = 5.0,
                         poll_s: float = 0.01) -> bool:
    """Block until `publisher` has at least `count` matched subscriptions; False on timeout.

    Discovery runs in the middleware's threads, so this needs no spinning and may be called
    in a node's constructor (before `run` spins it). Returns early (False) if the node's
    context is shut down.
    """
    deadline = time.monotonic() + timeout_s
    while publisher.get_subscription_count() < count:
        if time.monotonic() >= deadline or not node.context.ok():
            return False
        time.sleep(poll_s)
    return True


def _print_error(prog: str, message: str) -> None:
    sys.stderr.write(f"{prog}: error: {' '.join(str(message).split())}\n")
    sys.stderr.flush()


def _program_name() -> str:
    argv0 = sys.argv[0] if sys.argv and sys.argv[0] else "avic"
    return Path(argv0).stem or "avic"


def program_arguments(argv: Sequence[str]) -> list[str]:
    """The program's own arguments in `argv`: all but the ROS ones, from each `--ros-args` up to
    the next `--` or the end (rcl's and ros2 run's convention)."""
    own, in_ros = [], False
    for arg in argv:
        if arg == "--ros-args":
            in_ros = True
        elif in_ros and arg == "--":
            in_ros = False
        elif not in_ros:
            own.append(arg)
    return own


def wants_help(argv: Sequence[str]) -> bool:
    """True if `-h` or `--help` is among the program's own arguments of `argv` (program_arguments)."""
    return any(arg in HELP_FLAGS for arg in program_arguments(argv))


def node_about(node_class: Callable[[], Node]) -> str:
    """What a node is in one paragraph: the first of its class's module docstring."""
    module = inspect.getmodule(node_class)
    return (module.__doc__ or "").strip().split("\n\n")[0] if module is not None else ""


def node_help(node_class: Callable[[], Node], prog: str, usage: str | None = None) -> str:
    """The --help text of a node class: the usage, the first paragraph of the class's module
    docstring, how a params file addresses the node, and each parameter of `node_class.param_specs()`
    (ParamSpec.help), the very specs it validates with; NAME: the node's name (default `prog`).
    usage: the usage line (default: `ros2 run avic PROG [--ros-args ...]`)."""
    specs = list(node_class.param_specs()) if hasattr(node_class, "param_specs") else []
    name = getattr(node_class, "NAME", prog)
    usage = usage or f"ros2 run avic {prog} [--ros-args -p NAME:=VALUE ... --params-file FILE]"
    arguments = ("Arguments before --ros-args are the program's (-h, --help: this text); from --ros-args on "
                 "they are rcl's (-p, --params-file, -r, --log-level), where --help is unknown and refused.")
    rules = (f"Parameters: by -p, or in a params file under `{name}:` (the node's name) or a wildcard section "
             "(`/**:`, read by every node), in `ros__parameters:`. A name addressed to the node that is neither "
             "below nor ROS's own (use_sim_time, qos_overrides.*, ...) is refused at start (exit 2): a wildcard "
             "section holds only what every node it reaches declares.")
    lines = [f"usage: {usage}", "", node_about(node_class), "", textwrap.fill(arguments, width=100), "",
             textwrap.fill(rules, width=100), "",
             f"parameters of node {name} (name: type, default, constraints; description):"]
    lines += [spec.help() for spec in specs] if specs else ["  (none of its own)"]
    return "\n".join(lines) + "\n"


def _deliver(node: Node, timeout_s: float) -> None:
    """Wait until every subscriber of the node's reliable publishers acknowledged all they were
    sent, timeout_s at most in all; a warning names the topics still unacknowledged."""
    deadline = time.monotonic() + timeout_s
    late = []
    for pub in list(node.publishers):
        left = max(deadline - time.monotonic(), 0.0)
        try:
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                late.append(pub.topic_name)
        except Exception as exc:  # noqa: BLE001 - an invalid handle at shutdown: nothing to deliver
            late.append(f"{pub.topic_name} ({type(exc).__name__})")
    if late:
        node.get_logger().warn(f"not acknowledged by every subscriber within {timeout_s:g} s: {', '.join(late)}")


def run(node_factory: Callable[[], Node], args: Sequence[str] | None = None, *,
        prog: str | None = None, poll_s: float = 0.1, cleanup_timeout_s: float = CLEANUP_TIMEOUT_S,
        delivery_timeout_s: float = DELIVERY_TIMEOUT_S) -> int:
    """Initialise rclpy, build the node, spin it until asked to stop, clean up; return an exit code.

    args: the command line for rclpy.init (None: sys.argv); `--ros-args` in it set the
    parameters, remaps and log level. prog: the name in error lines (default argv[0]).
    poll_s: at most this long between two looks at the stop conditions (see module doc).
    cleanup_timeout_s: the longest the clean-up may take before the process ends (module doc).
    delivery_timeout_s: the longest the publishers wait for acknowledgements at the end (module doc).
    Returns 0 on a requested stop, 2 on an invalid parameter at start, 1 on another failure.
    With -h/--help among the program's arguments (wants_help), prints node_help(node_factory) and
    returns 0 before anything else (node_factory: a node class with `param_specs()` and `NAME`);
    any other argument of the program's own (not after --ros-args; args[0] is the program) is
    refused in one line, exit 2, before anything else too.
    """
    argv = sys.argv if args is None else args
    if wants_help(argv):
        sys.stdout.write(node_help(node_factory, prog or _program_name()))
        return EXIT_OK
    unknown = program_arguments(argv)[1:]
    if unknown:
        _print_error(prog or _program_name(), f"unrecognized arguments: {' '.join(unknown)} (a node takes its "
                     "parameters after --ros-args: -p NAME:=VALUE or --params-file FILE; --help lists them)")
        return EXIT_BAD_PARAMETER
    return spin_nodes(lambda: [node_factory()], args, prog=prog, poll_s=poll_s,
                      cleanup_timeout_s=cleanup_timeout_s, delivery_timeout_s=delivery_timeout_s)


def spin_nodes(build: Callable[[], list[Node]], args: Sequence[str] | None = None, *, prog: str | None = None,
               poll_s: float = 0.1, cleanup_timeout_s: float = CLEANUP_TIMEOUT_S,
               delivery_timeout_s: float = DELIVERY_TIMEOUT_S, bus=None) -> int:
    """`run` for the nodes that build() returns, all on one executor (composition.run_composed).

    The run ends when every node has finished (a node's failure ends it at once), on a stop
    request, or when a callback raises; an error line names the node when there are several.
    bus: an intra_process.IntraProcessBus the nodes were built on: sealed before the first spin,
    its first subscriber failure ends the run, its outbox is sent before the clean-up.
    The SIGINT and SIGTERM handlers stay installed when it returns: a node process's exit code is
    settled, and a signal during the interpreter's own exit (seen: the script's SIGTERM to a
    recorder past its grace time) must not end it as killed. A caller that goes on restores them.
    """
    prog = prog or _program_name()
    watch_stacks()
    global _stop
    stop = _stop = stop_signals()
    context = rclpy.get_default_context()
    nodes: list[Node] = []
    executor = None
    code = EXIT_FAILURE
    try:
        nodes, code = _start(build, args, context, prog)
        if nodes:
            executor = EventsExecutor(context=context)
            code = _spin(executor, nodes, bus, stop, context, poll_s, prog)
    finally:
        code = _end(executor, nodes, bus, context, code, prog, cleanup_timeout_s, delivery_timeout_s)
    return code


def stop_signal() -> str | None:
    """The signal that asked this process's run to stop ("SIGINT", "SIGTERM"), None if none has
    since the run started (spin_nodes); read by a node's release, e.g. the recorder's."""
    signum = None if _stop is None else _stop.signum
    return None if signum is None else signal.Signals(signum).name


def watch_stacks() -> None:
    """SIGUSR1 prints the Python stack of every thread on stderr, and the process goes on (module doc)."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)


@contextlib.contextmanager
def stack_deadline(timeout_s: float) -> Iterator[None]:
    """Run the block; if it outlives timeout_s (a callback or a release stuck, even with the GIL
    held), every thread's stack goes to stderr and the process ends with exit code 1."""
    faulthandler.dump_traceback_later(timeout_s, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def _start(build: Callable[[], list[Node]], args, context, prog: str) -> tuple[list[Node], int]:
    """rclpy initialised and the nodes built: (nodes, EXIT_OK), or ([], the exit code) with one
    line on stderr saying why not."""
    quick_log_callers()
    try:
        rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    except UnknownROSArgsError as exc:   # e.g. `--ros-args --help`: rcl has no --help
        _print_error(prog, f"unknown ROS arguments after --ros-args: {exc} (the program's own, "
                           "e.g. --help, go before --ros-args)")
        return [], EXIT_BAD_PARAMETER
    except Exception as exc:  # malformed --ros-args, bad domain id, ...
        _print_error(prog, f"cannot initialise ROS: {exc}")
        return [], EXIT_FAILURE
    try:
        return build(), EXIT_OK
    except ParameterError as exc:
        _print_error(prog, str(exc))
        return [], EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        return [], EXIT_OK
    except NodeError as exc:
        _print_error(prog, str(exc))
    except Exception as exc:
        _print_error(prog, f"{type(exc).__name__}: {exc}")
    return [], EXIT_FAILURE


def _spin(executor, nodes: list[Node], bus, stop, context, poll_s: float, prog: str) -> int:
    """Spin until a stop condition (module doc); the run's exit code."""
    for node in nodes:
        executor.add_node(node)
    if bus is not None:
        bus.executor = executor
        bus.stop_requested = lambda: stop.signum is not None
        for dds_subscription, node in bus.seal():
            node.destroy_subscription(dds_subscription)
    waiter, is_set = _all_finished(nodes)
    failure = bus.failure if bus is not None else Future()
    raised = None
    try:
        start_timer_thread(executor)
        spin_until(executor, waiter, lambda: (stop.signum is None and not is_set() and not failure.done()
                                              and context.ok()), poll_s, PACER)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # a callback raised
        traceback.print_exc()
        raised = exc
    code = verdict(nodes, raised, failure, waiter, prog)
    if stop.signum is not None:
        nodes[0].get_logger().info(f"stopping on {signal.Signals(stop.signum).name}")
    return code


def verdict(nodes: list[Node], raised: BaseException | None, failure: Future, waiter: Future, prog: str) -> int:
    """The exit code of a spin that ended: 1 if a callback raised (`raised`, or the bus's `failure`:
    (node name, exception)) or a node failed (`waiter`, _all_finished), with one line on stderr
    naming the node when there are several; else a node's own exit code, or 0."""
    name = (lambda node: f"{node.get_name()}: ") if len(nodes) > 1 else (lambda node: "")
    code = EXIT_OK
    if raised is not None:
        culprit = _node_of(raised, nodes)
        _print_error(prog, f"{name(culprit) if culprit else ''}a callback raised ({type(raised).__name__}: "
                           f"{raised}); stopping")
        code = EXIT_FAILURE
    if failure.done():
        node_name, exc = failure.result()
        traceback.print_exception(exc)
        _print_error(prog, f"{node_name}: a callback raised ({type(exc).__name__}: {exc}); stopping")
        code = EXIT_FAILURE
    elif waiter.done():
        node, exc, result = waiter.result()
        if exc is not None:
            _print_error(prog, f"{name(node)}{type(exc).__name__}: {exc}")
            code = EXIT_FAILURE
        elif isinstance(result, int) and not isinstance(result, bool):
            code = result
    return code


def _end(executor, nodes: list[Node], bus, context, code: int, prog: str, cleanup_timeout_s: float,
         delivery_timeout_s: float) -> int:
    """After the spin (module doc, teardown.py): deliver, release, then the DDS tear-down under
    the settled exit code, and the interpreter's exit bounded with it; returns that code."""
    with stack_deadline(cleanup_timeout_s + delivery_timeout_s):
        if bus is not None and context.ok():
            bus.flush()
        deadline = time.monotonic() + delivery_timeout_s
        for node in nodes:
            if context.ok():
                _deliver(node, max(deadline - time.monotonic(), 0.0))
        code = teardown.release(nodes, code, prog, EXIT_FAILURE)
    teardown.dds_teardown(executor, nodes, context, code, prog)
    teardown.bound_interpreter_exit(code, prog)
    return code


def _all_finished(nodes: list[Node]) -> tuple[Future, Callable[[], bool]]:
    """A Future done when every node's `finished` Future is (result (node, None, code) with the
    first non-zero exit code, else 0), or at once on a failure ((node, exception, None) or a
    non-zero code); and a test that every node's `finished` Event, if any, is set."""
    waiter = Future()
    futures = [(n, n.finished) for n in nodes if isinstance(getattr(n, "finished", None), Future)]
    events = [n.finished for n in nodes if isinstance(getattr(n, "finished", None), threading.Event)]

    def on_done(_=None) -> None:
        if waiter.done():
            return
        for node, f in futures:
            if f.done() and (f.exception() is not None or f.result() not in (None, 0)):
                waiter.set_result((node, f.exception(), None if f.exception() else f.result()))
                return
        if futures and all(f.done() for _, f in futures):
            waiter.set_result((futures[0][0], None, 0))

    for _, f in futures:
        f.add_done_callback(on_done)
    return waiter, (lambda: bool(events) and all(e.is_set() for e in events))


def _node_of(exc: BaseException, nodes: list[Node]) -> Node | None:
    """The innermost of `nodes` whose method is on the exception's traceback."""
    found = None
    tb = exc.__traceback__
    while tb is not None:
        owner = tb.tb_frame.f_locals.get("self")
        if any(owner is n for n in nodes):
            found = owner
        tb = tb.tb_next
    return found

