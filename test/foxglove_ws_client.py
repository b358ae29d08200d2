"""A Foxglove WebSocket protocol client written from the protocol's published spec, none of
foxglove-sdk's code: foxglove/ws-protocol, docs/spec.md (removed from that repository in
8e2a044 "Remove legacy spec"; read at its parent). foxglove-sdk serves the protocol as
subprotocol `foxglove.sdk.v1`, the spec calls it `foxglove.websocket.v1`; we offer both.

- Text messages are JSON objects with an `op`: the server sends `serverInfo` first, then
  `advertise` (`channels`: id, topic, encoding, schemaName, schema, schemaEncoding); the client
  sends `subscribe` (`subscriptions`: its own id and the channelId).
- Binary messages start with a 1-byte opcode; Message Data is 0x01, then uint32 subscription id,
  uint64 log time (ns), the payload; integers little-endian (spec, "Binary messages").

The transport is the `websockets` package's synchronous client.
"""
from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01
MESSAGE_DATA_HEADER = struct.Struct("<BIQ")   # opcode, subscription id, log time (ns)


@dataclass
class Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str | None


@dataclass
class Message:
    channel: Channel
    log_time_ns: int
    payload: bytes


class FoxgloveClient:
    def __init__(self, url: str, open_timeout_s: float = 10.0):
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout_s, max_size=None).__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[int, Channel] = {}
        self.statuses: list[dict] = []
        self.subscriptions: dict[int, Channel] = {}
        self.closed = False   # by the server (the viewer ended)

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> "FoxgloveClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _handle(self, frame) -> Message | None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg["op"]
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                for c in msg["channels"]:
                    self.channels[c["id"]] = Channel(c["id"], c["topic"], c["encoding"], c["schemaName"], c["schema"],
                                                     c.get("schemaEncoding"))
            elif op == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            elif op == "status":
                self.statuses.append(msg)
            return None
        opcode = frame[0]
        if opcode != MESSAGE_DATA:
            return None
        _, sub_id, log_time = MESSAGE_DATA_HEADER.unpack_from(frame, 0)
        return Message(self.subscriptions[sub_id], log_time, bytes(frame[MESSAGE_DATA_HEADER.size:]))

    def recv(self, timeout_s: float) -> Message | None:
        """The next Message Data within timeout_s (JSON messages on the way are handled), else None."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return None
            except ConnectionClosed:
                self.closed = True
                return None
            msg = self._handle(frame)
            if msg is not None:
                return msg

    def wait_for_topics(self, topics, timeout_s: float) -> dict[str, Channel]:
        """The advertised channel of each topic, waiting for advertisements up to timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            by_topic = {c.topic: c for c in self.channels.values()}
            if all(t in by_topic for t in topics):
                return by_topic
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"not advertised within {timeout_s} s: {sorted(set(topics) - set(by_topic))}")
            try:
                self._handle(self.ws.recv(timeout=left))
            except TimeoutError:
                pass

    def subscribe(self, channels) -> None:
        subs = []
        for channel in channels:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = channel
            subs.append({"id": sub_id, "channelId": channel.id})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
