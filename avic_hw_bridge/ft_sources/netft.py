"""F/T source `netft`: an ATI Net F/T (or Axia) streaming Raw Data Transfer (RDT) over UDP;
the protocol, its client and the source over it (pure, no ROS). The emulated sensor is
avic_hw_bridge.emulated.netft.

Protocol (ATI 9620-05-NET FT manual, "RDT"), all fields big-endian, sensor port 49152:
  request  (8 bytes):  uint16 command_header = 0x1234, uint16 command, uint32 sample_count
           commands: 0x0000 stop streaming, 0x0002 start real-time streaming,
           0x0003 start buffered streaming, 0x0042 set software bias; sample_count 0 = endless
  record   (36 bytes): uint32 rdt_sequence, uint32 ft_sequence, uint32 status,
           int32 Fx, Fy, Fz, Tx, Ty, Tz (counts)
Force = counts / counts_per_force (N), torque = counts / counts_per_torque (N m); both come
from the sensor's calibration (its web page, or netftapi2.xml: cfgcpf / cfgcpt), so they
are parameters here. `status` 0 is healthy; any set bit (bit 31: the sensor's error summary)
marks the sample faulty.

`NetFtClient` requests endless real-time streaming and keeps the newest record. It counts
lost records (gaps in rdt_sequence), rejects datagrams of the wrong size, and treats a
stream silent for `dropout_timeout_s` as a dropout: it then re-sends the start request with
exponential back-off (`retry_initial_s` doubling up to `retry_max_s`). A dropout longer than
`fault_after_s`, or a record with a non-zero status, latches a fault until `reset()`.
It has no thread: `poll()` (which `latest()` calls first) takes every datagram queued since
the last call, on its caller's thread (the driver's, once a step): a receive thread of its own
would wake at every record and take the interpreter lock from the control chain's cycle, which
shares the process in a composed hardware chain (bench/RESULTS.md, "Net F/T client without a
receive thread"). A record counts as
received when the kernel took it in (SO_TIMESTAMPNS, the wall clock, carried over to the
client's clock at the poll), not when a poll took it: after a stall, the newest record queued
may be old (the socket fills and drops what comes later), and it is judged by its age. Where
the socket gives no timestamp, the poll's time stands in. Dropouts and faults are judged by
the stream, not the data: silence counts from the last poll that took a good record, so a
backlog left while nobody polled (before the first step) is not a dropout; its stale records
just give no sample.

`NetFtSource` is the ft_sensor_driver's `netft` backend over a NetFtClient. The sensor runs on
its own clock, so the step stamped t_k (its /joint_states) takes the newest record not older
than `max_sample_age_s`. No fresh record (a dropout), or a latched fault, means no raw wrench
for that step; the source's state (ok, dropout, fault) goes to /diagnostics when it changes,
and a fault stays until reset() finds the stream healthy again.
"""
from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from avic_hw_bridge.ft_sources.base import FtSource

DEFAULT_PORT = 49152
COMMAND_HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_SET_BIAS = 0x0042
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
RECORD_SIZE = RECORD.size  # 36
STATUS_ERROR = 0x80000000
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)   # Linux; Python 3.11 does not name it
TIMESPEC = struct.Struct("@qq")                            # struct timespec (64-bit Linux)


class RdtError(ValueError):
    """A datagram that is not a valid RDT request or record."""


@dataclass(frozen=True)
class RdtRecord:
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple  # Fx, Fy, Fz, Tx, Ty, Tz (int32 counts)

    def wrench(self, counts_per_force: float, counts_per_torque: float) -> np.ndarray:
        c = self.counts
        return np.array([c[0] / counts_per_force, c[1] / counts_per_force, c[2] / counts_per_force,
                         c[3] / counts_per_torque, c[4] / counts_per_torque, c[5] / counts_per_torque])


def encode_request(command: int, sample_count: int = 0) -> bytes:
    return REQUEST.pack(COMMAND_HEADER, command, sample_count)


def decode_request(data: bytes) -> tuple[int, int]:
    """(command, sample_count); RdtError on a wrong size or header."""
    if len(data) != REQUEST.size:
        raise RdtError(f"an RDT request has {REQUEST.size} bytes, got {len(data)}")
    header, command, count = REQUEST.unpack(data)
    if header != COMMAND_HEADER:
        raise RdtError(f"bad command header 0x{header:04X}")
    return command, count


def encode_record(rdt_sequence: int, ft_sequence: int, status: int, counts) -> bytes:
    return RECORD.pack(rdt_sequence & 0xFFFFFFFF, ft_sequence & 0xFFFFFFFF, status & 0xFFFFFFFF,
                       *(int(c) for c in counts))


def decode_record(data: bytes) -> RdtRecord:
    """One 36-byte record; RdtError on any other size."""
    if len(data) != RECORD_SIZE:
        raise RdtError(f"an RDT record has {RECORD_SIZE} bytes, got {len(data)}")
    rdt, ft, status, *counts = RECORD.unpack(data)
    return RdtRecord(rdt, ft, status, tuple(counts))


def wrench_to_counts(wrench, counts_per_force: float, counts_per_torque: float) -> list[int]:
    """Inverse of RdtRecord.wrench, saturated to int32 (what a sensor would send)."""
    scale = (counts_per_force,) * 3 + (counts_per_torque,) * 3
    out = []
    for w, s in zip(wrench, scale):
        v = w * s if math.isfinite(w) else 0.0
        out.append(int(max(-(1 << 31), min((1 << 31) - 1, round(v)))))
    return out


@dataclass
class Sample:
    wrench: np.ndarray
    record: RdtRecord
    received: float          # the client's clock (time.monotonic()) when the kernel took it in


class NetFtClient:
    """Streams RDT records from one sensor; `latest()` is the newest good sample (read on the
    caller's thread: see the module docstring)."""

    def __init__(self, host: str, port: int = DEFAULT_PORT, *, counts_per_force: float = 1e6,
                 counts_per_torque: float = 1e6, dropout_timeout_s: float = 0.02,
                 fault_after_s: float = 0.5, retry_initial_s: float = 0.05, retry_max_s: float = 2.0,
                 clock=time.monotonic):
        if not counts_per_force > 0 or not counts_per_torque > 0:
            raise ValueError("counts_per_force and counts_per_torque must be > 0")
        if not 0 < dropout_timeout_s <= fault_after_s:
            raise ValueError("need 0 < dropout_timeout_s <= fault_after_s")
        if not 0 < retry_initial_s <= retry_max_s:
            raise ValueError("need 0 < retry_initial_s <= retry_max_s")
        self.address = (host, int(port))
        self.cpf, self.cpt = float(counts_per_force), float(counts_per_torque)
        self.dropout_timeout_s = float(dropout_timeout_s)
        self.fault_after_s = float(fault_after_s)
        self.retry_initial_s, self.retry_max_s = float(retry_initial_s), float(retry_max_s)
        self.clock = clock
        self.stats = {"records": 0, "lost": 0, "invalid": 0, "status_errors": 0, "dropouts": 0,
                      "requests": 0, "send_errors": 0}
        self.fault: str | None = None
        self._latest: Sample | None = None
        self._last_rdt: int | None = None
        self._in_dropout = False
        self._next_retry = 0.0
        self._retry = self.retry_initial_s
        self._started = self.clock()
        self._heard = self._started     # when a poll last took a good record: the stream's liveness
        self._open = False
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._ancillary = socket.CMSG_SPACE(TIMESPEC.size)
        except (OSError, AttributeError):   # no kernel receive time: the poll's
            self._ancillary = 0
        self.sock.connect(self.address)

    def start(self) -> "NetFtClient":
        self._request()
        self._open = True
        return self

    def close(self) -> None:
        self._open = False
        try:
            self.sock.send(encode_request(CMD_STOP))
        except OSError:
            pass
        self.sock.close()

    def __enter__(self):
        return self if self._open else self.start()

    def __exit__(self, *exc):
        self.close()

    def _request(self) -> None:
        self.stats["requests"] += 1
        try:
            self.sock.send(encode_request(CMD_START_REALTIME, 0))
        except OSError:  # e.g. ECONNREFUSED from an earlier datagram: retried by back-off
            self.stats["send_errors"] += 1

    def poll(self) -> None:
        """Take every datagram queued since the last poll, each received when the kernel took it
        in, then supervise the stream."""
        now, wall = self.clock(), time.time()
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(1024, self._ancillary)
            except OSError:   # nothing queued (BlockingIOError), or e.g. ECONNREFUSED: supervise retries
                break
            received = now
            for level, kind, value in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(value) >= TIMESPEC.size:
                    sec, nsec = TIMESPEC.unpack_from(value)
                    received = now - max(wall - (sec + nsec * 1e-9), 0.0)
            self.on_datagram(data, received)
        self.supervise()

    def on_datagram(self, data: bytes, received: float | None = None) -> None:
        """One received datagram, taken in at `received` (the client's clock; None: now).
        Public for tests and fuzzing."""
        try:
            rec = decode_record(data)
        except RdtError:
            self.stats["invalid"] += 1
            return
        self.stats["records"] += 1
        if self._last_rdt is not None:
            gap = (rec.rdt_sequence - self._last_rdt) & 0xFFFFFFFF
            if gap == 0 or gap > 0x7FFFFFFF:
                self.stats["invalid"] += 1      # duplicate or out of order: dropped
                return
            self.stats["lost"] += gap - 1
        self._last_rdt = rec.rdt_sequence
        if rec.status != 0:
            self.stats["status_errors"] += 1
            self.fault = self.fault or f"sensor status 0x{rec.status:08X}"
            return
        self._heard = self.clock()
        self._latest = Sample(rec.wrench(self.cpf, self.cpt), rec, self._heard if received is None else received)
        if self._in_dropout:
            self._in_dropout = False
            self._retry = self.retry_initial_s

    def supervise(self) -> None:
        """Dropout detection, back-off re-requests, fault latching (each poll)."""
        now = self.clock()
        silent = now - self._heard
        if silent <= self.dropout_timeout_s:
            return
        if not self._in_dropout:
            self._in_dropout = True
            self.stats["dropouts"] += 1
            self._next_retry = now
            self._retry = self.retry_initial_s
        if silent > self.fault_after_s and self.fault is None:
            self.fault = f"no RDT record for {silent:.3f} s (fault_after_s {self.fault_after_s:g})"
        due = now >= self._next_retry
        if due:
            self._next_retry = now + self._retry
            self._retry = min(2 * self._retry, self.retry_max_s)
            self._last_rdt = None  # a restarted sensor counts from anywhere
            self._request()

    def latest(self, max_age_s: float | None = None) -> Sample | None:
        """After a poll, the newest good sample, or None if there is none or it is older than max_age_s."""
        self.poll()
        s = self._latest
        if s is None or (max_age_s is not None and self.clock() - s.received > max_age_s):
            return None
        return s

    @property
    def in_dropout(self) -> bool:
        return self._in_dropout

    def reset(self) -> tuple[bool, str]:
        """Clear a latched fault if the stream is healthy now."""
        s = self.latest(self.dropout_timeout_s)
        if s is None:
            return False, "still no fresh RDT record"
        self.fault = None
        return True, "fault cleared"


STATE_LEVELS = {"ok": "ok", "dropout": "warn", "fault": "error"}
"""The /diagnostics level of each NetFtSource state."""


class NetFtSource(FtSource):
    """The newest fresh RDT record at each step, from a started NetFtClient (see the module docstring)."""

    backend = "netft"
    latches_faults = True

    def __init__(self, client: NetFtClient, params: Mapping[str, Any]):
        self.client = client
        self.params = params            # live: max_sample_age_s may change at run time
        self.state = "ok"
        self.missing = 0                # steps without a raw wrench
        self._events: list[tuple[str, str, dict]] = []

    @classmethod
    def open(cls, params: Mapping[str, Any]) -> NetFtSource:
        p = params
        client = NetFtClient(p["netft_host"], p["netft_port"], counts_per_force=p["counts_per_force"],
                             counts_per_torque=p["counts_per_torque"], dropout_timeout_s=p["dropout_timeout_s"],
                             fault_after_s=p["fault_after_s"], retry_initial_s=p["retry_initial_s"],
                             retry_max_s=p["retry_max_s"]).start()
        return cls(client, params)

    def drain(self) -> None:
        self.client.poll()

    def sample(self, ns: int) -> np.ndarray | None:
        client = self.client
        s = client.latest(self.params["max_sample_age_s"])   # polls the socket first
        if client.fault is not None:
            self.missing += 1
            self._set_state("fault", f"F/T fault latched: {client.fault}")
            return None
        if s is None:
            self.missing += 1
            self._set_state("dropout", "F/T dropout: no fresh RDT record")
            return None
        self._set_state("ok", "F/T stream ok")
        return s.wrench

    def _set_state(self, state: str, message: str) -> None:
        if state != self.state:
            self.state = state
            self._events.append((STATE_LEVELS[state], message, self.values()))

    def values(self) -> dict:
        return {**self.client.stats, "missing_steps": self.missing, "fault": self.client.fault or ""}

    def pop_events(self) -> list[tuple[str, str, dict]]:
        out, self._events = self._events, []
        return out

    def fault(self) -> str | None:
        return self.client.fault

    def status(self) -> tuple[str, str, dict]:
        return STATE_LEVELS[self.state], f"netft {self.state}", self.values()

    def reset(self) -> tuple[bool, str]:
        done, why = self.client.reset()
        if done:
            self._set_state("ok", "F/T fault reset")
        return done, why

    def close(self) -> None:
        self.client.close()
