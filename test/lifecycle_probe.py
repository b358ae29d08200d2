"""lifecycle_probe: a managed node (AvicLifecycleNode) with no device, whose transitions raise
when named in its `fail` parameter; for the lifecycle tests to reach what the drivers reach only
on a broken device, e.g. finalized with the process alive (a deactivate that raises goes to
ErrorProcessing, whose cleanup raises too).

    python test/lifecycle_probe.py --ros-args -p autostart:=false -p 'fail:=[deactivate, cleanup]'
"""
import sys

from rclpy.parameter import Parameter

from avic_ros.lifecycle import AvicLifecycleNode
from avic_ros.runtime import ParamSpec, run

FAIL = ParamSpec("fail", Parameter.Type.STRING_ARRAY, [""], "the transitions that raise (configure, activate, "
                 "deactivate, cleanup)", read_only=True)


class LifecycleProbe(AvicLifecycleNode):
    NAME = "lifecycle_probe"
    PARAMS = [FAIL]

    def __init__(self):
        super().__init__()
        self.autostart()

    def _maybe_fail(self, transition: str) -> None:
        if transition in self.params["fail"]:
            raise RuntimeError(f"{transition} fails as asked")

    def configure(self) -> None:
        self._maybe_fail("configure")

    def activate(self) -> None:
        self._maybe_fail("activate")

    def deactivate(self) -> None:
        self._maybe_fail("deactivate")

    def cleanup(self) -> None:
        self._maybe_fail("cleanup")


if __name__ == "__main__":
    sys.exit(run(LifecycleProbe))
