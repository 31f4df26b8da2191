"""The frames of a live-view tunnel, shared by the API (server/live_tunnel.py) and the worker
(worker/live/tunnel.py); plain asyncio, no FastAPI.

A worker on another host connects out to the API with one websocket and carries every
browser request for its job's live view over it. Each binary websocket message is a frame:
one byte of kind (bit 0x80 set: more parts of the same message follow), four bytes of
channel id (big-endian), the payload. A channel is one browser HTTP request (REQUEST, then
one RESPONSE) or one browser websocket (OPEN, OPENED, then BINARY/TEXT both ways, CLOSE from
either side). The API numbers the channels.

A message longer than PART goes as several frames and is put back together on the other
side, up to MAX_MESSAGE (viser's own limit), so no frame is ever near a websocket server's
size limit (uvicorn's 16 MiB) and one big scene message does not hold up the other channels
for its whole length. Every channel has a bounded queue (QUEUE messages); a channel whose
reader does not take a message within STALL_S is closed (1013), never buffered without end.
"""

from __future__ import annotations

import asyncio
import enum
import json
import struct
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

MAX_MESSAGE = 50 * 2**20
"""viser's own websocket message limit: the largest message either side relays."""
PART = 2**20
"""The most payload one frame carries."""
QUEUE = 64
"""Messages a channel holds before its reader takes them."""
STALL_S = 10.0
"""A channel whose queue stays full this long is closed (its reader is too slow)."""
MAX_CHANNELS = 64
"""Open channels per tunnel (browser websockets and requests in flight)."""
HEADER = struct.Struct(">BI")
MORE = 0x80
TRY_AGAIN_LATER = 1013
TOO_BIG = 1009


class Kind(enum.IntEnum):
    REQUEST = 1
    """API -> worker: {"path"}; an HTTP GET of the live view."""
    RESPONSE = 2
    """worker -> API: a 4-byte length, {"status", "type"}, the body."""
    OPEN = 3
    """API -> worker: {"path", "subprotocols"}; a browser websocket."""
    OPENED = 4
    """worker -> API: {"subprotocol"}; the worker's websocket to viser is open."""
    BINARY = 5
    TEXT = 6
    CLOSE = 7
    """Either way: {"code", "reason"}; the channel is over."""


class TunnelClosed(Exception):
    """The tunnel went away (or never answered) while a channel needed it."""


def frames(kind: Kind, channel: int, payload: bytes) -> Iterator[bytes]:
    """The frames of one message: parts of at most PART bytes, all but the last flagged."""
    for start in range(0, max(len(payload), 1), PART):
        end = start + PART
        flag = MORE if end < len(payload) else 0
        yield HEADER.pack(kind | flag, channel) + payload[start:end]


def meta(value: dict[str, Any]) -> bytes:
    return json.dumps(value).encode()


def read_meta(payload: bytes) -> dict[str, Any]:
    value = json.loads(payload or b"{}")
    return value if isinstance(value, dict) else {}


def response(status: int, kind: str, body: bytes) -> bytes:
    head = meta({"status": status, "type": kind})
    return struct.pack(">I", len(head)) + head + body


def read_response(payload: bytes) -> tuple[int, str, bytes]:
    (n,) = struct.unpack_from(">I", payload)
    head = read_meta(payload[4 : 4 + n])
    return int(head.get("status", 502)), str(head.get("type", "")), payload[4 + n :]


def close_payload(code: int = 1000, reason: str = "") -> bytes:
    return meta({"code": code, "reason": reason[:120]})


class Mux:
    """One side of a tunnel: sends messages as frames, puts received ones back together and
    hands them to their channel's bounded queue."""

    def __init__(self, send_bytes: Callable[[bytes], Awaitable[None]]) -> None:
        self._send_bytes = send_bytes
        self._lock = asyncio.Lock()
        self._parts: dict[int, tuple[int, bytearray]] = {}
        self.channels: dict[int, asyncio.Queue[tuple[Kind, bytes]]] = {}

    async def send(self, kind: Kind, channel: int, payload: bytes = b"") -> None:
        """Send one message; parts of other channels' messages may go between its parts."""
        for frame in frames(kind, channel, payload):
            async with self._lock:
                await self._send_bytes(frame)

    def add(self, channel: int) -> asyncio.Queue[tuple[Kind, bytes]]:
        queue: asyncio.Queue[tuple[Kind, bytes]] = asyncio.Queue(QUEUE)
        self.channels[channel] = queue
        return queue

    def drop(self, channel: int) -> None:
        self.channels.pop(channel, None)
        self._parts.pop(channel, None)

    def feed(self, frame: bytes) -> tuple[Kind, int, bytes] | None:
        """The message `frame` completes, else None (a part, or a frame too short);
        ValueError for a message beyond MAX_MESSAGE or an unknown kind."""
        if len(frame) < HEADER.size:
            return None
        flags, channel = HEADER.unpack_from(frame)
        kind, payload = Kind(flags & ~MORE), frame[HEADER.size :]
        held = self._parts.get(channel)
        if held is not None and held[0] != kind:  # a CLOSE cut a message short
            held = None
        buf = held[1] if held is not None else bytearray()
        buf += payload
        if len(buf) > MAX_MESSAGE + PART:
            self._parts.pop(channel, None)
            raise ValueError(f"channel {channel}: message over {MAX_MESSAGE} bytes")
        if flags & MORE:
            self._parts[channel] = (kind, buf)
            return None
        self._parts.pop(channel, None)
        return kind, channel, bytes(buf)

    async def deliver(self, channel: int, kind: Kind, payload: bytes) -> bool:
        """Queue a message for its channel (an unknown one's is dropped); a CLOSE ends it.

        True when the channel's reader left its queue full for STALL_S: the channel is then
        ended here (a CLOSE 1013 in place of what it held) and the caller tells the other side.
        """
        queue = self.channels.get(channel)
        if queue is None:
            return False
        try:
            await asyncio.wait_for(queue.put((kind, payload)), STALL_S)
        except TimeoutError:
            self.end(channel, close_payload(TRY_AGAIN_LATER, "reader too slow"))
            return True
        if kind == Kind.CLOSE:
            self.drop(channel)
        return False

    def end(self, channel: int, payload: bytes) -> None:
        """End a channel here: what its queue held is dropped for one CLOSE."""
        queue = self.channels.pop(channel, None)
        self._parts.pop(channel, None)
        if queue is None:
            return
        while queue.full():
            queue.get_nowait()
        queue.put_nowait((Kind.CLOSE, payload))

    def end_all(self) -> None:
        """Every channel gets a CLOSE (the tunnel is gone)."""
        for channel in list(self.channels):
            self.end(channel, close_payload(1001, "live view tunnel closed"))
        self._parts.clear()
