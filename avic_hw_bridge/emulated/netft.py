"""An emulated ATI Net F/T: the sensor side of RDT over UDP (ft_sources.netft), on a loopback
address only.

The drive emulators feed it the wrench of their simulated arm after each plant step
(emulated.arm); the ft_sensor_driver's netft source reads it as it would a real sensor.
"""
from __future__ import annotations

import ipaddress
import socket
import threading
import time

from avic_control.timebase import seconds
from avic_hw_bridge.ft_sources.netft import (CMD_START_BUFFERED, CMD_START_REALTIME, CMD_STOP, DEFAULT_PORT,
                                             STATUS_ERROR, RdtError, decode_request, encode_record,
                                             wrench_to_counts)

FT_FAULTS = {"ft_dropout": ("seconds",), "ft_status": ("status",), "ft_garbage": ("count",)}
"""The faults inject_ft injects and the keys each takes: silence for `seconds` (default
DROPOUT_S), status word `status` (default STATUS_ERROR), `count` datagrams of a wrong size
(default 1)."""
DROPOUT_S = 1.0
"""ft_dropout's default silence: twice ft_sensor_driver's default fault_after_s (0.5 s), so the
dropout latches its fault. At 0.5 s, the driver's limit itself, it latched or not by a few ms."""


def check_loopback(host: str) -> None:
    """Emulated sensors bind to loopback only (ValueError otherwise)."""
    if not ipaddress.ip_address(host).is_loopback:
        raise ValueError(f"the emulated sensor binds to a loopback address only, got {host}")


class NetFtServer:
    """An emulated Net F/T on a loopback address: answers RDT requests with streamed records.

    `update(wrench)` sets the wrench (N, N m, sensor frame) and sends one record to every
    streaming client at once (the emulator calls it at each SYNC; `stage(wrench)` converts the
    next one ahead, off the SYNC's path, and `update()` sends it); while no update comes,
    records repeat every 2 control periods (`period_ns`, integer ns), as a free-running sensor
    streams (not every period: with SYNCs about a period apart, that repeat could fall due
    between two and send a record twice, and its thread woke, taking the interpreter lock,
    every period). Fault injection: `pause(seconds)` (silence), `status` (a non-zero status
    word), `send_garbage(n)` (n datagrams of a wrong size).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 counts_per_force: float = 1e6, counts_per_torque: float = 1e6, period_ns: int):
        check_loopback(host)
        self.cpf, self.cpt = counts_per_force, counts_per_torque
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.repeat_s = 2 * seconds(period_ns)
        self.sock.settimeout(self.repeat_s)
        self.address = self.sock.getsockname()
        self.clients: dict = {}          # address -> remaining samples (0: endless)
        self.status = 0
        self.rdt_sequence = 0
        self.ft_sequence = 0
        self.requests = 0
        self._counts = [0] * 6
        self._staged = self._counts          # stage(): the counts the next update() sends
        self._silent_until = 0.0
        self._garbage = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="netft-server", daemon=True)
        self._last_sent = 0.0

    @property
    def port(self) -> int:
        return self.address[1]

    def start(self) -> "NetFtServer":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self.sock.close()

    def pause(self, seconds: float) -> None:
        self._silent_until = time.monotonic() + seconds

    def send_garbage(self, n: int = 1) -> None:
        self._garbage += n

    def stage(self, wrench) -> None:
        """The wrench the next update() without one sends, in counts now."""
        self._staged = wrench_to_counts(wrench, self.cpf, self.cpt)

    def update(self, wrench=None) -> None:
        """A new sample (None: the staged one) to every streaming client."""
        counts = self._staged if wrench is None else wrench_to_counts(wrench, self.cpf, self.cpt)
        with self._lock:
            self._counts = counts
            self.ft_sequence += 1
        self._send()

    def _send(self) -> None:
        """One record to every streaming client. Numbering and sending are one step under the
        lock: update() (the emulator's thread) and the repeat in _run() both send, and a record
        numbered first but sent second would arrive out of order."""
        if time.monotonic() < self._silent_until:
            return
        with self._lock:
            if not self.clients:
                return
            self.rdt_sequence += 1
            data = encode_record(self.rdt_sequence, self.ft_sequence, self.status, self._counts)
            for address, remaining in list(self.clients.items()):
                try:
                    if self._garbage > 0:
                        self._garbage -= 1
                        self.sock.sendto(data[:-5], address)
                        continue
                    self.sock.sendto(data, address)
                except OSError:
                    continue
                if remaining:
                    if remaining <= 1:
                        self.clients.pop(address, None)
                    else:
                        self.clients[address] = remaining - 1
            self._last_sent = time.monotonic()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, address = self.sock.recvfrom(64)
            except socket.timeout:
                data = None
            except OSError:
                if self._stop.is_set():
                    return
                data = None
            if data is not None:
                try:
                    command, count = decode_request(data)
                except RdtError:
                    continue
                self.requests += 1
                with self._lock:
                    if command in (CMD_START_REALTIME, CMD_START_BUFFERED):
                        self.clients[address] = count
                    elif command == CMD_STOP:
                        self.clients.pop(address, None)
            if time.monotonic() - self._last_sent >= self.repeat_s:
                self._send()


def inject_ft(ft: NetFtServer | None, kind: str, kw: dict) -> None:
    """Fault `kind` (FT_FAULTS) on the emulated sensor `ft`, for the drive emulators' inject();
    ValueError for any other kind, or with no sensor."""
    if kind == "ft_dropout" and ft is not None:
        ft.pause(float(kw.get("seconds", DROPOUT_S)))
    elif kind == "ft_status" and ft is not None:
        ft.status = int(kw.get("status", STATUS_ERROR))
    elif kind == "ft_garbage" and ft is not None:
        ft.send_garbage(int(kw.get("count", 1)))
    else:
        raise ValueError(f"unknown fault {kind!r} (or no F/T sensor for it)")
