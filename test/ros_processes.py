"""Start ROS nodes as separate OS processes for integration tests, and stop only those.

Each process gets `ros_environment(domain)` (loopback-only Fast DDS, one domain per test),
ROS_LOG_DIR under the test's tmp_path, the repository first on PYTHONPATH (so the working
tree is what runs, installed or not), its stdout and stderr in files under tmp_path, and its
own session (a Ctrl-C in the terminal reaches pytest, whose teardown stops the nodes).
Teardown sends SIGTERM to the PIDs this group started, waits, then SIGKILLs the ones left;
it never looks processes up by name.

The venv's ros_wheels_bootstrapper re-executes Python once (os.execve, same PID) to set
LD_LIBRARY_PATH; children inherit the finished environment and skip that step.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from avic_ros.env import ros_environment

REPO_ROOT = Path(__file__).resolve().parents[1]
NODE_MODULES = {
    "recorder": "avic_sim.nodes.recorder",
    "ft_sensor_driver": "avic_hw_bridge.nodes.ft_sensor_driver",
    "impedance_controller": "avic_ros.nodes.impedance_controller",
    "ik_resolver": "avic_ros.nodes.ik_resolver",
    "plant_sim": "avic_sim.nodes.plant_sim",
}
"""The simulated graph's executables and their modules (`python -m MODULE`), in start order."""


@dataclass
class RosProcess:
    """One started process. stdout/stderr go to files, read them with `stdout()`/`stderr()`."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    stdout_path: Path
    stderr_path: Path
    started_at: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait(self, timeout_s: float) -> int:
        """Exit code; raises subprocess.TimeoutExpired if still running after `timeout_s`."""
        return self.popen.wait(timeout=timeout_s)

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.running():
            self.popen.send_signal(signum)

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait up to `timeout_s`, then `kill()`. Returns the exit code."""
        if self.running():
            self.popen.send_signal(signal.SIGTERM)
            try:
                return self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.popen.wait(timeout=timeout_s)

    def kill(self) -> None:
        """SIGUSR1 first (an avic node prints every thread's stack on stderr: where it hung), then SIGKILL."""
        if self.running():
            self.popen.send_signal(signal.SIGUSR1)
            time.sleep(0.5)
            self.popen.kill()

    def wait_for_output(self, pattern: str, timeout_s: float, stream: str = "stdout") -> re.Match:
        """Wait until `pattern` (a regex) appears in stdout (or stderr); raise AssertionError
        with both streams if it does not, or if the process exits first."""
        deadline = time.monotonic() + timeout_s
        regex = re.compile(pattern, re.MULTILINE)
        while True:
            text = self.stdout() if stream == "stdout" else self.stderr()
            match = regex.search(text)
            if match:
                return match
            if not self.running() or time.monotonic() > deadline:
                state = "exited with %s" % self.popen.returncode if not self.running() else "timed out"
                raise AssertionError(
                    f"{self.name}: {pattern!r} not in {stream} ({state} after "
                    f"{time.monotonic() - self.started_at:.1f} s)\n--- stdout\n{self.stdout()}"
                    f"\n--- stderr\n{self.stderr()}")
            time.sleep(0.02)

    def udp_sockets(self) -> list[tuple[str, int]]:
        return udp_sockets(self.pid)


class RosProcessGroup:
    """The ROS processes of one test, all on one domain; `stop_all()` ends them."""

    def __init__(self, domain_id: int, log_dir: Path, base_env: Mapping[str, str] = os.environ):
        self.domain_id = domain_id
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env = ros_environment(domain_id, base_env)
        env["ROS_LOG_DIR"] = str(self.log_dir / "ros_log")
        env["PYTHONPATH"] = os.pathsep.join(
            [str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        env["PYTHONUNBUFFERED"] = "1"
        self.env = env
        self.processes: list[RosProcess] = []

    def start(self, name: str, argv: Sequence[str], extra_env: Mapping[str, str] | None = None) -> RosProcess:
        """Start `argv` (e.g. [sys.executable, "-m", "avic_sim.nodes.plant", "--ros-args", ...])."""
        index = len(self.processes)
        stdout_path = self.log_dir / f"{index:02d}_{name}.stdout"
        stderr_path = self.log_dir / f"{index:02d}_{name}.stderr"
        env = dict(self.env, **(extra_env or {}))
        with open(stdout_path, "wb") as out, open(stderr_path, "wb") as err:
            popen = subprocess.Popen(list(argv), env=env, cwd=self.log_dir, stdin=subprocess.DEVNULL,
                                     stdout=out, stderr=err, start_new_session=True)
        process = RosProcess(name, list(argv), popen, stdout_path, stderr_path)
        self.processes.append(process)
        return process

    def start_module(self, name: str, module: str, *args: str, **kw) -> RosProcess:
        """Start `python -m module args...` with this venv's interpreter."""
        return self.start(name, [sys.executable, "-m", module, *args], **kw)

    def start_script(self, name: str, script: str | os.PathLike, *args: str, **kw) -> RosProcess:
        """Start `python script args...` with this venv's interpreter."""
        return self.start(name, [sys.executable, str(script), *args], **kw)

    def stop_all(self, timeout_s: float = 5.0) -> dict[str, int]:
        """SIGTERM every still-running process this group started, then `kill()` stragglers."""
        for process in self.processes:
            process.signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes = {}
        for process in self.processes:
            try:
                codes[process.name] = process.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                codes[process.name] = process.popen.wait(timeout=timeout_s)
        return codes


def _socket_inodes(pid: int) -> set[str]:
    """The inodes of the sockets process `pid` holds open (its /proc fd links)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _sockets(pid: int, tables, listening: bool = False) -> list[tuple[str, int]]:
    """(local address, port) of each socket of `pid` in /proc/<pid>/net/<table> (listening: only
    those in state LISTEN, 0A)."""
    inodes = _socket_inodes(pid)
    out = []
    for table in tables:
        path = Path(f"/proc/{pid}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if len(fields) > 9 and fields[9] in inodes and (not listening or fields[3] == "0A"):
                address, port = fields[1].split(":")
                out.append((_proc_address(address), int(port, 16)))
    return out


def udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local IPv4 address, port) of every UDP socket that process `pid` holds, from /proc."""
    return _sockets(pid, ("udp", "udp6"))


def tcp_listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every listening TCP socket of process `pid` (IPv6 as hex), from /proc."""
    return _sockets(pid, ("tcp", "tcp6"), listening=True)


def _proc_address(hex_address: str) -> str:
    """/proc/net/{udp,tcp} write IPv4 addresses as little-endian hex (0100007F = 127.0.0.1)."""
    if len(hex_address) == 8:
        return ".".join(str(int(hex_address[i:i + 2], 16)) for i in (6, 4, 2, 0))
    return hex_address  # IPv6: left as is, the tests only expect IPv4
