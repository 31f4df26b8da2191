"""The API's end of the live-view tunnels, for a job whose worker runs on another host.

Such a worker (`rolah worker --api-url URL`) connects out to
`/api/v1/jobs/{id}/live/tunnel` with one websocket once its job's viser view is up, sending
the bearer token and its lease (`X-Rolah-Attempt`, `X-Rolah-Lease`): only the worker holding
the job's running attempt may attach, a newer tunnel of that attempt replaces the old one,
and the tunnel is closed as soon as the row no longer has that attempt running (checked every
WATCH_S). The live proxy (server/live_proxy.py) sends a job's browser requests and websockets
over its tunnel (server/live_frames.py) instead of to 127.0.0.1:live_port; the worker opens
no port but viser's on its own loopback.

The tunnels are in the memory of the API process they attached to (`app.state.live_tunnels`).
`rolah serve` runs one API process; behind several, a job's live view answers only through
the one its worker reached (route /jobs/ID/live/ to one process, or run one).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import secrets
from typing import Any

from fastapi import WebSocket
from sqlalchemy.exc import OperationalError
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from server.db import Database
from server.deps import token_problem
from server.live_frames import (
    MAX_CHANNELS,
    TOO_BIG,
    TRY_AGAIN_LATER,
    Kind,
    Mux,
    TunnelClosed,
    close_payload,
    meta,
    read_meta,
    read_response,
)
from server.models import Job, JobStatus

ATTEMPT_HEADER = "X-Rolah-Attempt"
LEASE_HEADER = "X-Rolah-Lease"
WATCH_S = 2.0
"""How often an attached tunnel's lease is checked against the job row."""
ANSWER_S = 10.0
"""How long a request or a websocket open waits for the worker's answer."""
POLICY_VIOLATION = 1008
SENT_CLOSED = (RuntimeError, OSError, WebSocketDisconnect)
log = logging.getLogger("rolah.live")


def tunnels(app: Any) -> dict[int, Tunnel]:
    """job id -> its attached tunnel, in this API process."""
    registry: dict[int, Tunnel] | None = getattr(app.state, "live_tunnels", None)
    if registry is None:
        registry = app.state.live_tunnels = {}
    return registry


def same_lease(job: Job, attempt: int, lease: str) -> bool:
    return (
        job.status == JobStatus.running
        and job.attempt == attempt
        and secrets.compare_digest((job.lease_token or "").encode(), lease.encode())
    )


def holds(db: Database, job_id: int, attempt: int, lease: str) -> bool:
    """Whether (attempt, lease) is the job's running attempt now."""
    with db.read() as s:
        job = s.get(Job, job_id)
    return job is not None and same_lease(job, attempt, lease)


def current(app: Any, job: Job) -> Tunnel | None:
    """The job's tunnel, if one is attached by the worker of its running attempt."""
    tunnel = tunnels(app).get(job.id)
    if tunnel is None or not same_lease(job, tunnel.attempt, tunnel.lease):
        return None
    return tunnel


class Tunnel:
    """One worker's attached websocket, carrying its job's live-view channels."""

    def __init__(self, websocket: WebSocket, job_id: int, attempt: int, lease: str) -> None:
        self.websocket, self.job_id, self.attempt, self.lease = websocket, job_id, attempt, lease
        self.mux = Mux(websocket.send_bytes)
        self._ids = itertools.count(1)

    async def send(self, kind: Kind, channel: int, payload: bytes = b"") -> None:
        try:
            await self.mux.send(kind, channel, payload)
        except SENT_CLOSED as e:
            raise TunnelClosed(f"the tunnel is gone ({type(e).__name__})") from e

    def _channel(self) -> tuple[int, asyncio.Queue[tuple[Kind, bytes]]]:
        if len(self.mux.channels) >= MAX_CHANNELS:
            raise TunnelClosed(f"{MAX_CHANNELS} live-view channels open already")
        channel = next(self._ids)
        return channel, self.mux.add(channel)

    async def _answer(self, queue: asyncio.Queue[tuple[Kind, bytes]]) -> tuple[Kind, bytes]:
        try:
            return await asyncio.wait_for(queue.get(), ANSWER_S)
        except TimeoutError as e:
            raise TunnelClosed(f"no answer from the worker in {ANSWER_S:g} s") from e

    async def fetch(self, path: str) -> tuple[int, str, bytes]:
        """GET `path` of the job's viser server: (status, content type, body)."""
        channel, queue = self._channel()
        try:
            await self.send(Kind.REQUEST, channel, meta({"path": path}))
            kind, payload = await self._answer(queue)
        finally:
            self.mux.drop(channel)
        if kind != Kind.RESPONSE:
            raise TunnelClosed(str(read_meta(payload).get("reason") or "no response"))
        return read_response(payload)

    async def open(self, path: str, protocols: list[str]) -> tuple[int, str | None]:
        """Open a websocket to the job's viser server: (channel, its subprotocol)."""
        channel, queue = self._channel()
        try:
            await self.send(Kind.OPEN, channel, meta({"path": path, "subprotocols": protocols}))
            kind, payload = await self._answer(queue)
        except TunnelClosed:
            self.mux.drop(channel)
            raise
        if kind != Kind.OPENED:
            self.mux.drop(channel)
            raise TunnelClosed(str(read_meta(payload).get("reason") or "refused"))
        subprotocol = read_meta(payload).get("subprotocol")
        return channel, subprotocol if isinstance(subprotocol, str) else None

    async def relay(self, websocket: WebSocket, channel: int) -> None:
        """A browser's websocket <-> the channel, until either side closes."""
        queue = self.mux.channels[channel]
        up = asyncio.create_task(self._from_browser(websocket, channel))
        down = asyncio.create_task(_to_browser(websocket, queue))
        try:
            await asyncio.wait([up, down], return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (up, down):
                task.cancel()
            with contextlib.suppress(asyncio.CancelledError, *SENT_CLOSED, TunnelClosed):
                await up
            code = 1000
            with contextlib.suppress(asyncio.CancelledError, *SENT_CLOSED):
                code = await down
            if channel in self.mux.channels:  # the browser left first: tell the worker
                self.mux.drop(channel)
                with contextlib.suppress(TunnelClosed):
                    await self.send(Kind.CLOSE, channel, close_payload(1000, "browser left"))
            with contextlib.suppress(*SENT_CLOSED):
                await websocket.close(code=code)

    async def _from_browser(self, websocket: WebSocket, channel: int) -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is not None:
                await self.send(Kind.BINARY, channel, data)
            else:
                await self.send(Kind.TEXT, channel, (message.get("text") or "").encode())

    async def serve(self, db: Database) -> tuple[int, str]:
        """Read the worker's frames until it leaves or the lease ends: the close to send."""
        reader = asyncio.create_task(self._read())
        watch = asyncio.create_task(self._watch(db))
        try:
            done, _ = await asyncio.wait([reader, watch], return_when=asyncio.FIRST_COMPLETED)
            return done.pop().result()
        finally:
            for task in (reader, watch):
                task.cancel()
            self.mux.end_all()

    async def _read(self) -> tuple[int, str]:
        while True:
            message = await self.websocket.receive()
            if message["type"] == "websocket.disconnect":
                return 1000, "worker left"
            data = message.get("bytes")
            try:
                item = self.mux.feed(data) if data else None
            except ValueError as e:
                return TOO_BIG, str(e)
            if item is None or item[0] in (Kind.REQUEST, Kind.OPEN):
                continue  # a part, or a frame only the API sends
            if await self.mux.deliver(item[1], item[0], item[2]):
                stalled = close_payload(TRY_AGAIN_LATER, "browser too slow")
                await self.send(Kind.CLOSE, item[1], stalled)

    async def _watch(self, db: Database) -> tuple[int, str]:
        while True:
            await asyncio.sleep(WATCH_S)
            try:
                ok = await run_in_threadpool(holds, db, self.job_id, self.attempt, self.lease)
            except OperationalError:  # a busy database: look again next time
                continue
            if not ok:
                return 1000, "the job's attempt is no longer running"


async def _to_browser(websocket: WebSocket, queue: asyncio.Queue[tuple[Kind, bytes]]) -> int:
    """The worker's messages on one channel to the browser; the close code to end with."""
    while True:
        kind, payload = await queue.get()
        if kind == Kind.BINARY:
            await websocket.send_bytes(payload)
        elif kind == Kind.TEXT:
            await websocket.send_text(payload.decode("utf-8", "replace"))
        elif kind == Kind.CLOSE:
            code = read_meta(payload).get("code", 1000)
            return code if isinstance(code, int) and 1000 <= code < 5000 else 1000


def _lease_of(websocket: WebSocket) -> tuple[int, str] | None:
    attempt = websocket.headers.get(ATTEMPT_HEADER, "")
    lease = websocket.headers.get(LEASE_HEADER, "")
    if not attempt.isdigit() or not lease or len(attempt) > 9:
        return None
    return int(attempt), lease


async def attach(websocket: WebSocket, job_id: int) -> None:
    """The tunnel endpoint: bearer token, no Origin (not a browser), the running lease."""
    lease = _lease_of(websocket)
    if token_problem(websocket) is not None or "origin" in websocket.headers or lease is None:
        await websocket.close(code=POLICY_VIOLATION)
        return
    db: Database = websocket.app.state.db
    if not await run_in_threadpool(holds, db, job_id, *lease):
        await websocket.close(code=POLICY_VIOLATION, reason="not the job's running attempt")
        return
    await websocket.accept()
    tunnel = Tunnel(websocket, job_id, *lease)
    registry = tunnels(websocket.app)
    old, registry[job_id] = registry.get(job_id), tunnel
    if old is not None:
        with contextlib.suppress(*SENT_CLOSED):
            await old.websocket.close(code=1000, reason="replaced by a newer tunnel")
    log.info("job %s attempt %s: live-view tunnel attached", job_id, lease[0])
    try:
        code, reason = await tunnel.serve(db)
    finally:
        if registry.get(job_id) is tunnel:
            del registry[job_id]
    log.info("job %s attempt %s: live-view tunnel closed (%s)", job_id, lease[0], reason)
    with contextlib.suppress(*SENT_CLOSED):
        await websocket.close(code=code, reason=reason)
