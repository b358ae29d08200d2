"""A CAN bus between processes of one host over UDP multicast that costs what a CAN adapter does:
python-can's `udp_multicast` transport, with compact frames, no echo of a bus's own frames, and
a burst sent as one datagram.

python-can's UdpMulticastBus sends every frame as its own datagram, a msgpack map of eleven
fields, and hands a bus its own frames back (the kernel loops multicast to every member, the
sender included). With the emulated EPOS4s at 1 kHz the master and the emulator each read about
eight datagrams a SYNC, four of them their own, one select, recvmsg and decode each, and every
frame sent woke the other process once (bench/bench_emulator.py measures the two side by side).
A real adapter (SocketCAN, PCAN) does not echo by default, and its frames cost a system call or
less. Here:
- a datagram is the sender's tag (4 random bytes per bus) and one or more frames, each
  `arbitration id (u32 LE) | flags (u8) | dlc (u8) | data length (u8) | data`; flags: bit 0
  extended id, 1 remote, 2 error frame, 3 CAN FD, 4 bit-rate switch, 5 error state indicator;
- a bus's own datagrams do not reach it: a socket filter (classic BPF, Linux) drops those with
  its tag in the kernel, so its own frames cost it no wake-up, select or recvmsg; where no
  filter can be attached, and for a datagram queued before it was, the bus drops them unread;
- the frames one thread sends inside `burst(bus)` go out together when the block ends, in
  order, as one datagram: the cycle's RPDOs and SYNC, the drives' TPDOs for one SYNC (the
  drive buses and the emulators mark their bursts; on any other bus `burst` does nothing);
- `prepared(bus, frames)` encodes a burst now and sends it later in one call (the emulated
  drives answer a SYNC with the TPDOs they sampled after the last one);
- the timestamp is the kernel's arrival time (SO_TIMESTAMPNS), the same for the frames of one
  datagram;
- `receive(bus, ...)` hands a datagram's data frames on as (id, data, timestamp), what canopen's
  Network.notify takes, without a can.Message for each (the drive buses and the emulators read
  so: a Message and python-can's and canopen's listener layers cost ~5 us of Python a frame).
Group, port, socket options and hop limit are udp_multicast's (GeneralPurposeUdpMulticastBus);
the wire is not: every end of a bus uses this interface (hardware.BusConfig `avic_udp`).
"""
from __future__ import annotations

import collections
import contextlib
import ctypes
import functools
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable

import can
from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus

LOG = logging.getLogger(__name__)

TAG_BYTES = 4
FRAME = struct.Struct("<IBBB")
EXTENDED, REMOTE, ERROR, FD, BRS, ESI = (1 << i for i in range(6))
MAX_DATAGRAM = 1400          # a burst longer than this goes out in more datagrams
SO_ATTACH_FILTER = 26        # Linux, <asm-generic/socket.h>
UDP_HEADER_BYTES = 8         # a UDP socket's filter sees the datagram from its UDP header on


def drop_own(sock: socket.socket, tag: bytes) -> bool:
    """Attach to `sock` a socket filter that drops, in the kernel, every datagram whose first
    TAG_BYTES are `tag` (classic BPF: load the payload's first word, equal: keep 0 bytes, else
    all). False where the OS takes no such filter (not Linux): the caller then drops them."""
    program = [(0x20, 0, 0, UDP_HEADER_BYTES),           # ld [8]: the tag, big-endian
               (0x15, 0, 1, int.from_bytes(tag, "big")),  # jeq #tag, next, skip one
               (0x06, 0, 0, 0),                           # ret #0: drop
               (0x06, 0, 0, 0xFFFFFFFF)]                  # ret #-1: the whole datagram
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *op) for op in program))
    try:      # struct sock_fprog {unsigned short len; struct sock_filter *filter;}: copied by the kernel
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HL", len(program), ctypes.addressof(code)))
    except OSError:
        return False
    return True


def encode(msg: can.Message) -> bytes:
    """One frame of a datagram."""
    flags = (msg.is_extended_id * EXTENDED | msg.is_remote_frame * REMOTE | msg.is_error_frame * ERROR
             | msg.is_fd * FD | msg.bitrate_switch * BRS | msg.error_state_indicator * ESI)
    data = bytes(msg.data)
    return FRAME.pack(msg.arbitration_id, flags, msg.dlc, len(data)) + data


def split(datagram: bytes) -> list[tuple[int, int, int, bytes]]:
    """The frames of a datagram (after its tag) as (arbitration id, flags, dlc, data);
    can.CanOperationError if it holds anything else."""
    frames, at, end = [], TAG_BYTES, len(datagram)
    try:
        while at < end:
            arbitration_id, flags, dlc, n = FRAME.unpack_from(datagram, at)
            at += FRAME.size
            if at + n > end:
                raise ValueError(f"{n} data bytes announced, {end - at} left")
            frames.append((arbitration_id, flags, dlc, datagram[at:at + n]))
            at += n
    except (struct.error, ValueError) as exc:
        raise can.CanOperationError(f"not an avic_udp datagram ({end} bytes): {exc}") from exc
    if not frames:
        raise can.CanOperationError("not an avic_udp datagram: no frame")
    return frames


def message(frame: tuple[int, int, int, bytes], timestamp: float) -> can.Message:
    """One frame of split() as python-can's Message (its checks: can.CanOperationError)."""
    arbitration_id, flags, dlc, data = frame
    try:
        return can.Message(
            timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=bool(flags & EXTENDED),
            is_remote_frame=bool(flags & REMOTE), is_error_frame=bool(flags & ERROR), is_fd=bool(flags & FD),
            bitrate_switch=bool(flags & BRS), error_state_indicator=bool(flags & ESI), dlc=dlc, data=data, check=True)
    except (ValueError, TypeError) as exc:
        raise can.CanOperationError(f"not an avic_udp datagram: {exc}") from exc


def decode(datagram: bytes, timestamp: float) -> list[can.Message]:
    """The frames of a datagram (after its tag); can.CanOperationError if it holds anything else."""
    return [message(frame, timestamp) for frame in split(datagram)]


def receive(bus: can.BusABC, timeout: float | None, on_data, on_other) -> bool:
    """Hand on what `bus` received, waiting at most `timeout` s for it: each data frame to
    on_data(arbitration id, data (a bytearray, as a can.Message holds it), timestamp) - what
    canopen's MessageListener hands its Network.notify -, each other frame (error, remote) to
    on_other(can.Message). On an avic_udp bus that is one datagram, all its frames checked
    before any is handed on and its classic standard-id data frames never made into
    can.Messages (UdpCanBus.receive); on any other bus one frame. A raise in on_data or
    on_other is logged and the other frames still handed on, as canopen's MessageListener
    does. False if nothing came."""
    if isinstance(bus, UdpCanBus):
        return bus.receive(timeout, on_data, on_other)
    msg = bus.recv(timeout)
    if msg is None:
        return False
    _hand_on([msg], msg.timestamp, on_data, on_other)
    return True


def _hand_on(frames: list, timestamp: float, on_data, on_other) -> None:
    """frames (split()'s tuples received at `timestamp`, or can.Messages) to on_data or on_other."""
    for frame in frames:
        try:
            if type(frame) is tuple:
                on_data(frame[0], bytearray(frame[3]), timestamp)
            elif frame.is_error_frame or frame.is_remote_frame:
                on_other(frame)
            else:
                on_data(frame.arbitration_id, frame.data, frame.timestamp)
        except Exception:  # noqa: BLE001 - a handler's error must not stop the reception
            LOG.exception("CAN reception: a receive handler raised")


@contextlib.contextmanager
def burst(bus: can.BusABC):
    """The frames this thread sends on `bus` inside the block go out together at its end (one
    datagram) if `bus` is an avic_udp bus; on any other bus each goes out as it is sent."""
    if isinstance(bus, UdpCanBus):
        with bus.burst():
            yield
    else:
        yield


def prepared(bus: can.BusABC, frames: list[tuple[int, bytes]]) -> Callable[[], None]:
    """Data frames with standard ids, (id, data), encoded now; the call returned sends them in
    order: as one burst on an avic_udp bus, one by one on any other."""
    if isinstance(bus, UdpCanBus):
        return functools.partial(bus.send_datagrams, bus.datagrams([FRAME.pack(i, 0, len(d), len(d)) + d
                                                                    for i, d in frames]))
    messages = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]

    def send() -> None:
        for msg in messages:
            bus.send(msg)
    return send


class UdpCanBus(can.BusABC):
    """python-can bus `avic_udp`: channel an IPv6 (or IPv4) multicast group, `port` its UDP port."""

    def __init__(self, channel: str, port: int = 43113, hop_limit: int = 1, **kwargs):
        super().__init__(channel, **kwargs)
        self.channel_info = f"avic_udp {channel} port {port}"
        self._multicast = GeneralPurposeUdpMulticastBus(channel, port, hop_limit)
        self._tag = os.urandom(TAG_BYTES)
        drop_own(self._multicast._socket, self._tag)
        self._can_protocol = can.CanProtocol.CAN_FD
        self._received: collections.deque = collections.deque()   # decoded, not yet returned
        self._burst = threading.local()        # .frames: this thread's open burst (burst())

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._received:
            got = self._datagram(timeout)
            if got is None:
                return None, False
            self._received.extend(decode(*got))
        return self._received.popleft(), False

    def _datagram(self, timeout: float | None) -> tuple[bytes, float] | None:
        """The next datagram of another bus and its arrival time, or None after `timeout` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            got = self._multicast.recv(left)
            if not got:
                return None
            datagram, _, timestamp = got
            if datagram[:TAG_BYTES] != self._tag:
                return datagram, timestamp

    def receive(self, timeout: float | None, on_data, on_other) -> bool:
        """udp_can.receive on this bus: what recv() decoded and has not returned, else the next
        datagram."""
        if self._received:
            frames, timestamp = list(self._received), 0.0
            self._received.clear()
        else:
            got = self._datagram(timeout)
            if got is None:
                return False
            datagram, timestamp = got
            frames = split(datagram)
            for i, frame in enumerate(frames):     # classic standard-id data frames stay tuples
                arbitration_id, flags, dlc, data = frame
                if flags or dlc != len(data) or dlc > 8 or arbitration_id > 0x7FF:
                    frames[i] = message(frame, timestamp)
        _hand_on(frames, timestamp, on_data, on_other)
        return True

    @contextlib.contextmanager
    def burst(self):
        """This thread's frames inside the block, as one datagram at its end (nested: the outer
        block's end)."""
        if getattr(self._burst, "frames", None) is not None:
            yield
            return
        self._burst.frames = []
        try:
            yield
        finally:
            frames, self._burst.frames = self._burst.frames, None
            if frames:
                self._send(frames, None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        held = getattr(self._burst, "frames", None)
        if held is not None:
            held.append(encode(msg))
        else:
            self._send([encode(msg)], timeout)

    def _send(self, frames: list[bytes], timeout: float | None) -> None:
        self.send_datagrams(self.datagrams(frames), timeout)

    def datagrams(self, frames: list[bytes]) -> list[bytes]:
        """Encoded frames as this bus's datagrams (MAX_DATAGRAM bytes at most each)."""
        out, datagram = [], self._tag
        for frame in frames:
            if len(datagram) + len(frame) > MAX_DATAGRAM:
                out.append(datagram)
                datagram = self._tag
            datagram += frame
        return out + [datagram] if frames else out

    def send_datagrams(self, datagrams: list[bytes], timeout: float | None = None) -> None:
        for datagram in datagrams:
            self._multicast.send(datagram, timeout)

    def fileno(self) -> int:
        return self._multicast.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._multicast.shutdown()
