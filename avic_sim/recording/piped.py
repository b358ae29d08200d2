"""PipedRunWriter: a run's MCAP file written by a process of its own, fed CDR bytes over a pipe
(the composed chain's recording: its process only frames each message and hands it to the OS;
the MCAP writing, ~5 us of Python a message, holds no lock of the chain's interpreter).

The parent opens the file (so that a file that cannot be written fails at once, in the parent)
and starts the writing process with subprocess (fork and exec in C, no Python between them:
safe in a process whose other threads run rclpy and DDS), the file's descriptor passed to it,
the pipe its stdin, its stdout a pipe back for its status. Frames on the pipe: FRAME (kind,
channel, log time ns, publish time ns, length) then the payload: CHANNEL and METADATA (JSON), MESSAGE (the CDR),
END (the avic_run_end record, JSON), after which the process closes the file with its summary,
says CLOSED and exits 0.

`write_serialized` appends a message's frame to a buffer of at most `limit` bytes and returns
True; with the buffer full (the process behind, the pipe full) the message is not taken but
counted (`overflow`, {topic: count}) and it returns False. Once SEND_S passed since the buffer
was last handed over, `flush_if_due()` (a step's end, a timer) or write_serialized itself (a
writer that never idles: a lockstep chain) writes it to the pipe without ever blocking: what
the pipe cannot take now stays buffered. Not at every step: a write wakes the writing process,
and on the project's VM that wake-up costs the writer ~20 us of CPU (bench/RESULTS.md, "Fewer
wake-ups of other processes"). The pipe holds PIPE_SIZE bytes where the OS allows it.

A write the process cannot do (a full disk) ends it: it says ERROR errno strerror and exits 1,
leaving what reached the disk for `avic recover`; the parent's next flush_if_due (or close)
raises that OSError. A process that ends otherwise (killed) is an OSError too (EPIPE).
The process is a session of its own (a Ctrl-C to the run's process group does not reach it) and
ignores SIGINT and SIGTERM: it ends when its parent closes the pipe, which the OS also does when
the parent dies (SIGKILL included): at end of file without END, it writes every
frame it got, closes its open chunk and leaves the file without its summary, as a killed writer
would, for `avic recover`; so a kill of the parent loses only what it had not yet handed to the
pipe. `fifo_priority` > 0: the process runs at SCHED_FIFO at that priority (when allowed).

`derive` ({"factory": "module:name", "args": {...}}, JSON): in the writing process, factory(**args)
gives what derives messages from those written (the recorder's /markers: its RecordedMarkers):
its `channels` ((topic, type, qos), ...) are added to the file and `derive(topic, cdr)` returns
(topic, cdr, log time ns) to write after each message, at its publish time; their counts are
added to the end record's message_counts. A factory or derive that raises stops the deriving
only (one line on stderr); the file goes on.
"""
from __future__ import annotations

import errno
import fcntl
import importlib
import json
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from avic_control.realtime import schedule_fifo
from avic_sim.recording.metadata import RUN_METADATA
from avic_sim.recording.writer import CHUNK_SIZE, FLUSH_PERIOD_NS, FLUSH_WALL_S, McapRunWriter

FRAME = struct.Struct("<BHqqI")  # kind, channel, log time (ns), publish time (ns), payload length
CHANNEL, METADATA, MESSAGE, END = 1, 2, 3, 4
CLOSED, ERROR = b"CLOSED", b"ERROR"
BUFFER_LIMIT = 8 * 1024 * 1024   # bytes waiting for the pipe at most: ~5 s of a 1 kHz chain
PIPE_SIZE = 1024 * 1024          # the pipe's capacity asked for (Linux F_SETPIPE_SZ)
READ_SIZE = 256 * 1024          # the writing process reads the pipe this much at a time
SEND_S = 0.01                    # write_serialized hands the buffer to the pipe at least this often (wall s)
CLOSE_TIMEOUT_S = 30.0           # close(): the longest the process may take to finish the file


class PipedRunWriter:
    """McapRunWriter's interface, the writing done by a process of its own (module doc)."""

    def __init__(self, path, metadata: dict[str, str] | None = None, compression: str | None = None,
                 flush_period_ns: int | None = FLUSH_PERIOD_NS, flush_wall_s: float | None = FLUSH_WALL_S,
                 chunk_size: int = CHUNK_SIZE, fifo_priority: int = 0, limit: int = BUFFER_LIMIT,
                 derive: dict | None = None):
        self.path = Path(path)
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        config = {"path": str(self.path), "fd": fd, "compression": compression, "chunk_size": chunk_size,
                  "flush_period_ns": flush_period_ns, "flush_wall_s": flush_wall_s, "fifo_priority": fifo_priority,
                  "derive": derive}
        try:   # -m from this checkout's root: the writing process runs the same code as this one
            self._proc = subprocess.Popen([sys.executable, "-m", __name__, json.dumps(config)],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,),
                                          cwd=Path(__file__).resolve().parents[2], start_new_session=True)
        finally:
            os.close(fd)
        self._pipe = self._proc.stdin.fileno()
        try:
            fcntl.fcntl(self._pipe, fcntl.F_SETPIPE_SZ, PIPE_SIZE)
        except OSError:
            pass   # the OS's default capacity (64 KiB): the buffer takes the rest
        os.set_blocking(self._pipe, False)
        self.limit = int(limit)
        self._lock = threading.Lock()
        self._buffer = bytearray()
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self.overflow: dict[str, int] = {}
        self.message_count = 0
        self.error: OSError | None = None
        self._closed = False
        self._send_at = time.monotonic() + SEND_S
        if metadata:
            self.add_metadata(RUN_METADATA, metadata)

    @property
    def pid(self) -> int:
        """The writing process."""
        return self._proc.pid

    def add_channel(self, topic: str, type_name: str, qos: str | None = None) -> int:
        """Register a topic (once); qos: offered_qos_profiles YAML (default: the writer's)."""
        with self._lock:
            if topic not in self._channels:
                self._channels[topic] = len(self._channels)
                self._counts[topic] = 0
                self._frame(CHANNEL, self._channels[topic], 0, 0,
                            json.dumps({"topic": topic, "type": type_name, "qos": qos}).encode())
            return self._channels[topic]

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            self._frame(METADATA, 0, 0, 0, json.dumps({"name": name, "data": {str(k): str(v) for k, v in data.items()}})
                        .encode())

    def write_serialized(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> bool:
        """Queue one CDR message for the file (publish time: the log time unless given): True, or
        False if the buffer was full (counted); OSError if the process failed."""
        channel = self._channels[topic]
        with self._lock:
            if self._closed:
                raise ValueError("write to a closed PipedRunWriter")
            if len(self._buffer) + FRAME.size + len(data) > self.limit:
                self.overflow[topic] = self.overflow.get(topic, 0) + 1
                return False
            self._frame(MESSAGE, channel, log_time_ns, log_time_ns if publish_time_ns is None else publish_time_ns,
                        data)
            self._counts[topic] += 1
            self.message_count += 1
            if time.monotonic() >= self._send_at:
                self._send()
            return True

    def _frame(self, kind: int, channel: int, ns: int, publish_ns: int, payload: bytes) -> None:
        self._buffer += FRAME.pack(kind, channel, int(ns), int(publish_ns), len(payload))
        self._buffer += payload

    def flush(self) -> None:
        """Hand the buffer to the pipe now, as much as it takes; OSError if the process failed."""
        with self._lock:
            if not self._closed:
                self._send()

    def flush_if_due(self) -> bool:
        """Hand the buffer to the pipe, as much as it takes now, if SEND_S passed since the last
        time (True then); OSError if the process failed."""
        with self._lock:
            if self._closed:
                return False
            if self.error is not None:
                raise self.error
            if time.monotonic() < self._send_at:
                return False
            self._send()
            return True

    def _send(self) -> None:
        if self.error is not None:
            raise self.error
        self._send_at = time.monotonic() + SEND_S
        try:
            while self._buffer:
                sent = os.write(self._pipe, self._buffer)
                del self._buffer[:sent]
        except BlockingIOError:
            pass            # the pipe is full: the rest goes next time
        except BrokenPipeError:
            raise self._failed() from None

    def _failed(self, said: bytes | None = None) -> OSError:
        """The process ended early: its own reason (its ERROR line, `said` or read now), or how it
        ended."""
        code = self._proc.wait()
        if said is None:
            said = self._proc.stdout.read() or b""
        for line in said.splitlines():
            if line.startswith(ERROR + b" "):
                number, _, text = line[len(ERROR) + 1:].decode(errors="replace").partition(" ")
                self.error = OSError(int(number) if number.isdigit() else errno.EIO, text)
                return self.error
        how = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        self.error = OSError(errno.EPIPE, f"the recording process ended ({how})")
        return self.error

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def close(self, end_metadata: dict[str, str] | None = None) -> dict[str, int]:
        """Write end_metadata (avic_run_end), wait for the process to close the file; OSError if
        it could not."""
        with self._lock:
            if self._closed:
                return self.counts()
            self._frame(END, 0, 0, 0, json.dumps({str(k): str(v) for k, v in (end_metadata or {}).items()}).encode())
            self._closed = True
            try:
                os.set_blocking(self._pipe, True)
                self._send()
                self._proc.stdin.close()
                said = self._proc.stdout.read()
                self._proc.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
                raise OSError(errno.ETIMEDOUT, f"the recording process did not close the file in "
                                               f"{CLOSE_TIMEOUT_S:g} s") from None
            except BrokenPipeError:
                raise self._failed() from None
            if CLOSED not in said.splitlines():
                raise self._failed(said)
        return self.counts()

    def abandon(self) -> None:
        """Stop writing: the process ends, the file left as it is on disk (for `avic recover`)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._proc.stdin.close()
            except OSError:
                pass
            try:
                self._proc.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


# --- the writing process -----------------------------------------------------------------------

def serve(fd: int, config: dict, status) -> int:
    """Write the frames read from `fd` (the pipe) into the file of `config`, closing the open chunk
    every flush_wall_s while none come; 0 at END or at the pipe's end, 1 after a write that failed
    (ERROR said on `status`, a binary file)."""
    writer = None
    try:
        writer = McapRunWriter(config["path"], chunk_size=config["chunk_size"], compression=config["compression"],
                               flush_period_ns=config["flush_period_ns"], flush_wall_s=config["flush_wall_s"],
                               fd=config["fd"])
        channels: dict[int, str] = {}
        deriver, derived = _deriver(config.get("derive"), writer)   # derived: its topics
        pending = bytearray()
        while True:
            if not select.select([fd], [], [], config["flush_wall_s"] or None)[0]:
                writer.flush_if_due()
                continue
            data = os.read(fd, READ_SIZE)
            if not data:                 # the parent closed the pipe or is gone: what came is on disk
                writer.flush()
                writer.abandon()
                return 0
            pending += data
            at = 0
            while len(pending) - at >= FRAME.size:
                kind, channel, ns, publish_ns, size = FRAME.unpack_from(pending, at)
                end = at + FRAME.size + size
                if end > len(pending):
                    break
                payload = bytes(pending[at + FRAME.size:end])
                at = end
                if kind == MESSAGE:
                    writer.write_serialized(channels[channel], payload, ns, publish_ns)
                    if deriver is not None:
                        deriver = _derive(deriver, writer, channels[channel], payload, publish_ns)
                elif kind == CHANNEL:
                    spec = json.loads(payload)
                    writer.add_channel(spec["topic"], spec["type"], spec["qos"])
                    channels[channel] = spec["topic"]
                elif kind == METADATA:
                    spec = json.loads(payload)
                    writer.add_metadata(spec["name"], spec["data"])
                elif kind == END:
                    writer.close(_with_counts(json.loads(payload), writer, derived) or None)
                    status.write(CLOSED + b"\n")
                    status.flush()
                    return 0
            del pending[:at]
    except OSError as exc:
        if writer is not None:
            writer.abandon()
        status.write(ERROR + f" {exc.errno or errno.EIO} {exc.strerror or exc}\n".encode())
        status.flush()
        return 1


def _deriver(spec: dict | None, writer: McapRunWriter):
    """(the derive hook of `spec`, its topics) with its channels added; (None, ()) without one or
    when it cannot be made (said on stderr)."""
    if not spec:
        return None, ()
    try:
        module, _, name = spec["factory"].partition(":")
        deriver = getattr(importlib.import_module(module), name)(**spec["args"])
        for topic, type_name, qos in deriver.channels:
            writer.add_channel(topic, type_name, qos)
    except Exception as exc:  # noqa: BLE001 - the recording goes on without what it derives
        print(f"recording process: no {spec.get('factory')}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return None, ()
    return deriver, tuple(topic for topic, _, _ in deriver.channels)


def _derive(deriver, writer: McapRunWriter, topic: str, payload: bytes, publish_ns: int):
    """Write what deriver makes of one message; the deriver, or None once it raised (said)."""
    try:
        out = deriver.derive(topic, payload)
    except Exception as exc:  # noqa: BLE001 - as in _deriver
        print(f"recording process: deriving stopped: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return None
    for d_topic, data, log_ns in out:
        writer.write_serialized(d_topic, data, log_ns, publish_ns)
    return deriver


def _with_counts(end: dict, writer: McapRunWriter, topics) -> dict:
    """The end record with the writer's counts of the derived `topics` in its message_counts."""
    if topics and "message_counts" in end:
        counts = writer.counts()
        end["message_counts"] = json.dumps({**json.loads(end["message_counts"]), **{t: counts[t] for t in topics}},
                                           sort_keys=True)
    return end


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the parent ends it, by closing the pipe
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    config = json.loads(argv[0])
    said = schedule_fifo(config["fifo_priority"])
    if config["fifo_priority"] > 0 and not said.startswith("SCHED_FIFO"):
        print(f"recording process: {said}", file=sys.stderr)
    return serve(sys.stdin.fileno(), config, sys.stdout.buffer)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
