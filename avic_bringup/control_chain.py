"""control_chain: the control chain's nodes in one process (a ROS 2 composition container).

    control_chain --node ft_sensor_driver --ros-args --params-file config/ft_sensor_driver.yaml ... \\
                  --node impedance_controller --ros-args ... --node ik_resolver --ros-args ... \\
                  --node plant_sim --ros-args ...            (or servo_bridge)

Each `--node NAME` is one of the executables below; the arguments up to the next `--node` are
its command line, the same as its own process would get (parameters files, `-p`, `-r`).
The nodes are built in order and spin together on one executor; the chain's messages between
them go in-process (avic_ros.intra_process), to a composed recorder (`--node recorder`, last:
it writes the run's MCAP on a thread of its own from the objects the nodes publish) and over
DDS to the other processes (a recorder of its own, viewers) once the cycle's /joint_command is out: when it is delivered, or with
servo_bridge in free-run once the next SYNC is sent, in the wait for the drives' answer
(AvicNode.hold_deferred, send_deferred). scripts/run_sim.sh and run_hw.sh
start it with `--composed`. Exit codes: 0 when every node ended its run, 2 on an invalid
parameter, 1 when a node failed or raised; the error line names the node. `control_chain
--help` lists the nodes it can hold, `control_chain --node NAME --help` NAME's parameters
(composition.container_help, runtime.node_help), both before anything is built.
"""
from __future__ import annotations

import sys

from avic_hw_bridge.nodes.ft_sensor_driver import FtSensorDriver
from avic_hw_bridge.nodes.servo_bridge import ServoBridge
from avic_ros.composition import container_help, run_composed
from avic_ros.nodes.ik_resolver import IkResolverNode
from avic_ros.nodes.impedance_controller import ImpedanceController
from avic_ros.runtime import HELP_FLAGS, program_arguments, wants_help
from avic_sim.nodes.plant_sim import PlantSim
from avic_sim.nodes.recorder import Recorder

COMPONENTS = {
    "ft_sensor_driver": FtSensorDriver,
    "impedance_controller": ImpedanceController,
    "ik_resolver": IkResolverNode,
    "plant_sim": PlantSim,
    "recorder": Recorder,
    "servo_bridge": ServoBridge,
}
"""The nodes a container can hold: executable name -> node class."""


def parse(argv: list[str]) -> list[tuple[str, list[str]]]:
    """`--node NAME args... --node NAME args...` -> [(NAME, args), ...]; ValueError on anything else
    (a node's own argument other than --help before its --ros-args included)."""
    groups: list[tuple[str, list[str]]] = []
    for arg in argv:
        if groups and groups[-1][0] == "--node":
            name = arg
            if name not in COMPONENTS:
                raise ValueError(f"--node {name}: not a composable node (one of {', '.join(COMPONENTS)})")
            if name in (n for n, _ in groups[:-1]):
                raise ValueError(f"--node {name}: given twice")
            groups[-1] = (name, [])
        elif arg == "--node":
            groups.append(("--node", []))
        elif groups:
            groups[-1][1].append(arg)
        else:
            raise ValueError(f"{arg!r} before the first --node")
    if not groups or groups[-1][0] == "--node":
        raise ValueError("usage: control_chain --node NAME [--ros-args ...] [--node NAME ...]")
    for name, args in groups:
        unknown = [a for a in program_arguments(args) if a not in HELP_FLAGS]
        if unknown:
            raise ValueError(f"--node {name}: unrecognized arguments: {' '.join(unknown)} (a node takes its "
                             "parameters after --ros-args: -p NAME:=VALUE or --params-file FILE)")
    return groups


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if wants_help(argv[:argv.index("--node")] if "--node" in argv else argv):
        sys.stdout.write(container_help("control_chain", __doc__.split("\n\n")[0],
                                        COMPONENTS))
        return 0
    try:
        groups = parse(argv)
    except ValueError as exc:
        sys.stderr.write(f"control_chain: error: {exc}\n")
        return 2
    return run_composed([(name, COMPONENTS[name], args) for name, args in groups], prog="control_chain")


if __name__ == "__main__":
    sys.exit(main())
