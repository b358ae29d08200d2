"""Several avic nodes in one process, as ROS 2 composition does, with in-process delivery.

    run_composed([("ft_sensor_driver", FtSensorDriver, ["--ros-args", "--params-file", ...]), ...])

Each node is built with its own command line (`--ros-args` parameters files, `-p`, `-r`
remaps), exactly what its own process would get, and none of the process's: rclpy's
`cli_args` with `use_global_arguments=False`. AvicNode takes them from `node_options()` while
the container builds it, so a node does not know how it was started. Every node then runs on
one EventsExecutor (runtime.spin_nodes), its topics between composed nodes on an
intra_process.IntraProcessBus.
An invalid parameter exits 2, a node's failure or a callback that raises exits 1, each with
one line naming the node. `-h`/`--help` in a node's command line (before its `--ros-args`)
prints that node's help (runtime.node_help) and exits 0 before anything is built;
container_help is the container's own.
"""
from __future__ import annotations

import contextlib
import contextvars
import sys
import textwrap
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

from rclpy.node import Node

from avic_ros.delivery import BusDelivery, Delivery
from avic_ros.intra_process import IntraProcessBus
from avic_ros.runtime import (EXIT_OK, NodeError, ParameterError, node_about, node_help, spin_nodes,
                                      wants_help)

NODE_ARGS = "[--ros-args -p NAME:=VALUE ... --params-file FILE]"


@dataclass(frozen=True)
class Composed:
    """What a node being built in a container gets: its command line and its delivery, on the
    process's bus."""

    cli_args: tuple[str, ...]
    delivery: Delivery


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


def container_help(prog: str, description: str, components: Mapping[str, Callable[[], Node]]) -> str:
    """The --help text of a container `prog`: its usage, `description`, how each node gets its own
    command line, and each node it can hold (name: its module docstring's first paragraph)."""
    usage = f"ros2 run avic {prog} --node NODE {NODE_ARGS} [--node NODE {NODE_ARGS}] ..."
    how = (f"Each `--node NODE` builds one of the nodes below in this process, in order; the arguments up to "
           "the next --node are its own command line, the one its own process would get (-p, --params-file, -r), "
           f"and none of another's. `{prog} --node NODE --help` (or `NODE --help`) lists NODE's parameters.")
    lines = [f"usage: {usage}", "", description.strip(), "", textwrap.fill(how, width=100), "", "composable nodes:"]
    for name, factory in components.items():
        about = " ".join(node_about(factory).split()).removeprefix(f"{name}: ")
        lines.append(textwrap.fill(about, width=100, initial_indent=f"  {name:22} ", subsequent_indent=" " * 25))
    return "\n".join(lines) + "\n"


def run_composed(components: Sequence[tuple[str, Callable[[], Node], Sequence[str]]], *, prog: str,
                 flush_after: str = "/joint_command", **run_kw) -> int:
    """Build each (label, node class or factory, its command line) in order, spin them together,
    clean up; the exit code of runtime.spin_nodes. flush_after: see intra_process. A node whose
    command line asks for help (runtime.wants_help): its node_help on stdout, 0, nothing built."""
    asked = [(label, factory) for label, factory, cli_args in components if wants_help(cli_args)]
    if asked:
        sys.stdout.write("\n".join(node_help(factory, label, usage=f"ros2 run avic {prog} ... --node {label} "
                                                                     f"{NODE_ARGS} [--node ...]")
                                   for label, factory in asked))
        return EXIT_OK
    bus = IntraProcessBus(None, flush_after=flush_after)
    delivery = BusDelivery(bus)

    def build() -> list[Node]:
        nodes = []
        for label, factory, cli_args in components:
            try:
                with _building(Composed(tuple(cli_args), delivery)):
                    nodes.append(factory())
            except ParameterError as exc:
                raise ParameterError(exc.name, exc.value, exc.reason, node=label) from None
            except Exception as exc:
                raise NodeError(f"{label}: {type(exc).__name__}: {exc}") from exc
        return nodes

    return spin_nodes(build, [prog], prog=prog, bus=bus, **run_kw)
