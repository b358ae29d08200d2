"""Several avic nodes in one process, as ROS 2 composition does, with in-process delivery.

    run_composed([("ft_sensor_driver", FtSensorDriver, ["--ros-args", "--params-file", ...]), ...])

Each node is built with its own command line (`--ros-args` parameters files, `-p`, `-r`
remaps), exactly what its own process would get, and none of the process's: rclpy's
`cli_args` with `use_global_arguments=False`. AvicNode takes them from `node_options()` while
the container builds it, so a node does not know how it was started. Every node then runs on
one EventsExecutor (runtime.spin_nodes), its topics between composed nodes on an
intra_process.IntraProcessBus, which also publishes the step bundle (from the first node).
An invalid parameter exits 2, a node's failure or a callback that raises exits 1, each with
one line naming the node.
"""
from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from rclpy.node import Node

from avic_control.ros.intra_process import IntraProcessBus
from avic_control.ros.runtime import NodeError, ParameterError, spin_nodes


@dataclass(frozen=True)
class Composed:
    """What a node being built in a container gets: its command line and the process's bus."""

    cli_args: tuple[str, ...]
    bus: IntraProcessBus


_BUILDING: contextvars.ContextVar[Composed | None] = contextvars.ContextVar("avic_composed", default=None)


def composed() -> Composed | None:
    """The container's settings for the node being built now; None outside a container."""
    return _BUILDING.get()


def node_options() -> dict:
    """rclpy Node keyword arguments of the node being built: its own command line in a container."""
    c = composed()
    return {} if c is None else {"cli_args": list(c.cli_args), "use_global_arguments": False}


@contextlib.contextmanager
def _building(settings: Composed) -> Iterator[None]:
    token = _BUILDING.set(settings)
    try:
        yield
    finally:
        _BUILDING.reset(token)


def run_composed(components: Sequence[tuple[str, Callable[[], Node], Sequence[str]]], *, prog: str,
                 flush_after: str = "/joint_command", **run_kw) -> int:
    """Build each (label, node class or factory, its command line) in order, spin them together,
    clean up; the exit code of runtime.spin_nodes. flush_after: see intra_process."""
    bus = IntraProcessBus(None, flush_after=flush_after)

    def build() -> list[Node]:
        nodes = []
        for label, factory, cli_args in components:
            try:
                with _building(Composed(tuple(cli_args), bus)):
                    nodes.append(factory())
            except ParameterError as exc:
                raise ParameterError(exc.name, exc.value, exc.reason, node=label) from None
            except Exception as exc:
                raise NodeError(f"{label}: {type(exc).__name__}: {exc}") from exc
        if nodes:
            bus.attach_bundle(nodes[0])   # the step bundle for the recorder (intra_process)
        return nodes

    return spin_nodes(build, [prog], prog=prog, bus=bus, **run_kw)
