"""The worker's end of a live-view tunnel: the job's viser view, reached through the API.

A worker on another host than the API (`rolah worker --api-url URL`, `ROLAH_API_URL`)
connects out, once its job's viser server is up, to `URL/api/v1/jobs/ID/live/tunnel` with
the API token (`Authorization: Bearer`, from ROLAH_TOKEN or the data dir's token file) and
its lease, and serves what the API sends over it (server/live_frames.py): each browser
request becomes a GET of 127.0.0.1:PORT, each browser websocket a websocket to it. The worker
listens on nothing but viser's loopback port. The tunnel runs on its own thread and event
loop; when it drops (the API restarted) it connects again, waiting 0.5 s doubling to 8 s,
until `close()` (the job's end).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Coroutine
from typing import Any, cast
from urllib.parse import urlsplit, urlunsplit

import httpx
import websockets
from websockets.typing import Subprotocol

from server.jobqueue import Lease
from server.live_frames import (
    MAX_MESSAGE,
    PART,
    TRY_AGAIN_LATER,
    Kind,
    Mux,
    close_payload,
    meta,
    read_meta,
    response,
)
from server.live_tunnel import ATTEMPT_HEADER, LEASE_HEADER
from server.settings import TOKEN_FILE, Settings

log = logging.getLogger("rolah.live")
QUIET = logging.getLogger("rolah.live.tunnel")
"""The websockets library's logger for the tunnel: at DEBUG it would print the request's
headers, the token's among them, so it never goes below INFO."""
QUIET.setLevel(logging.INFO)
RETRY_S = (0.5, 8.0)
Queue = asyncio.Queue[tuple[Kind, bytes]]
UNREACHABLE = (OSError, TimeoutError, websockets.InvalidHandshake, websockets.ConnectionClosed)


def read_token(settings: Settings) -> str | None:
    """ROLAH_TOKEN, else the data dir's token file; None when neither is there (a worker
    never makes a token up)."""
    if settings.token:
        return settings.token
    path = settings.data_dir / TOKEN_FILE
    return path.read_text().strip() if path.exists() else None


def tunnel_url(api_url: str, job_id: int) -> str:
    """ws(s)://HOST/api/v1/jobs/ID/live/tunnel for http(s)://HOST[/prefix]."""
    parts = urlsplit(api_url)
    scheme = {"http": "ws", "https": "wss"}.get(parts.scheme, parts.scheme)
    path = parts.path.rstrip("/") + f"/api/v1/jobs/{job_id}/live/tunnel"
    return urlunsplit((scheme, parts.netloc, path, "", ""))


class LiveTunnel:
    """The tunnel of one attempt's live view, on its own thread."""

    def __init__(self, api_url: str, token: str, lease: Lease, port: int) -> None:
        self.url, self.lease, self.port = tunnel_url(api_url, lease.job_id), lease, port
        self._headers = {
            "Authorization": f"Bearer {token}",
            ATTEMPT_HEADER: str(lease.attempt),
            LEASE_HEADER: lease.token,
        }
        self.attached = threading.Event()
        """Set while the API has the tunnel."""
        self.attaches = 0
        self._loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        self._tasks: set[asyncio.Task[None]] = set()
        self._thread = threading.Thread(
            target=self._run,
            name=f"live-tunnel-{lease.job_id}",
            daemon=True,
        )

    def start(self) -> LiveTunnel:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    def close(self, timeout: float = 5.0) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has ended already
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    async def _main(self) -> None:
        delay, failures = RETRY_S[0], 0
        while not self._stop.is_set():
            try:
                await self._attach_once()
                delay, failures = RETRY_S[0], 0
            except UNREACHABLE as e:
                failures += 1
                level = logging.WARNING if failures == 1 else logging.DEBUG
                log.log(level, "job %s: live-view tunnel: %s", self.lease.job_id, _why(e))
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), delay)
            delay = min(delay * 2, RETRY_S[1])

    async def _attach_once(self) -> None:
        async with websockets.connect(
            self.url,
            additional_headers=self._headers,
            max_size=PART + 1024,
            compression=None,
            open_timeout=10,
            proxy=None,
            logger=QUIET,
        ) as ws:
            self.attaches += 1
            self.attached.set()
            log.info("job %s: live view attached to the API", self.lease.job_id)
            try:
                await self._serve(ws)
            finally:
                self.attached.clear()
        log.info("job %s: live view detached (%s)", self.lease.job_id, ws.close_reason or "closed")

    async def _serve(self, ws: websockets.ClientConnection) -> None:
        mux = Mux(ws.send)
        reader = asyncio.create_task(self._read(ws, mux))
        stop = asyncio.create_task(self._stop.wait())
        try:
            done, _ = await asyncio.wait([reader, stop], return_when=asyncio.FIRST_COMPLETED)
            if reader in done:
                reader.result()  # the API closed it (ConnectionClosed): connect again
        finally:
            tasks = [reader, stop, *self._tasks]
            for task in tasks:
                task.cancel()
            mux.end_all()
            await asyncio.gather(*tasks, return_exceptions=True)

    def _spawn(self, work: Coroutine[Any, Any, None]) -> None:
        task = asyncio.create_task(work)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _read(self, ws: websockets.ClientConnection, mux: Mux) -> None:
        async for frame in ws:
            item = mux.feed(frame) if isinstance(frame, bytes) else None
            if item is None:
                continue
            kind, channel, payload = item
            if kind == Kind.REQUEST:
                self._spawn(self._http(mux, channel, payload))
            elif kind == Kind.OPEN:
                self._spawn(self._socket(mux, channel, mux.add(channel), payload))
            elif await mux.deliver(channel, kind, payload):
                await mux.send(Kind.CLOSE, channel, close_payload(TRY_AGAIN_LATER, "viser slow"))

    async def _http(self, mux: Mux, channel: int, payload: bytes) -> None:
        path = str(read_meta(payload).get("path", ""))
        try:
            async with httpx.AsyncClient(timeout=10) as client:
                r = await client.get(
                    f"http://127.0.0.1:{self.port}/{path}", headers={"Accept-Encoding": "identity"}
                )
            answer = response(r.status_code, r.headers.get("content-type", ""), r.content)
            if len(r.content) > MAX_MESSAGE:
                answer = response(502, "text/plain", b"live-view file over the tunnel's limit")
        except httpx.HTTPError as e:
            answer = response(502, "text/plain", f"live view unreachable: {e}".encode())
        with contextlib.suppress(websockets.ConnectionClosed):
            await mux.send(Kind.RESPONSE, channel, answer)

    async def _socket(self, mux: Mux, channel: int, queue: Queue, payload: bytes) -> None:
        asked = read_meta(payload).get("subprotocols") or []
        protocols = [cast(Subprotocol, p) for p in asked if isinstance(p, str)]
        try:
            upstream = await websockets.connect(
                f"ws://127.0.0.1:{self.port}/",
                subprotocols=protocols or None,
                max_size=MAX_MESSAGE,
                compression=None,
                open_timeout=10,
                proxy=None,
            )
        except UNREACHABLE:
            mux.drop(channel)
            await mux.send(Kind.CLOSE, channel, close_payload(1011, "live view unreachable"))
            return
        async with upstream:
            await mux.send(Kind.OPENED, channel, meta({"subprotocol": upstream.subprotocol}))
            await _relay(mux, channel, queue, upstream)


async def _relay(
    mux: Mux, channel: int, queue: Queue, upstream: websockets.ClientConnection
) -> None:
    """viser's websocket <-> the channel, until either side closes."""
    up = asyncio.create_task(_from_viser(mux, channel, upstream))
    down = asyncio.create_task(_to_viser(queue, upstream))
    try:
        await asyncio.wait([up, down], return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (up, down):
            task.cancel()
        for task in (up, down):
            with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
                await task
        if channel in mux.channels:  # viser closed first: tell the API
            mux.drop(channel)
            with contextlib.suppress(websockets.ConnectionClosed):
                await mux.send(Kind.CLOSE, channel, close_payload(1000, "live view closed"))


async def _from_viser(mux: Mux, channel: int, upstream: websockets.ClientConnection) -> None:
    async for data in upstream:
        if isinstance(data, bytes):
            await mux.send(Kind.BINARY, channel, data)
        else:
            await mux.send(Kind.TEXT, channel, data.encode())


async def _to_viser(queue: Queue, upstream: websockets.ClientConnection) -> None:
    while True:
        kind, payload = await queue.get()
        if kind == Kind.BINARY:
            await upstream.send(payload)
        elif kind == Kind.TEXT:
            await upstream.send(payload.decode("utf-8", "replace"))
        elif kind == Kind.CLOSE:
            return


def _why(e: BaseException) -> str:
    if isinstance(e, websockets.InvalidStatus):
        return f"refused by the API (HTTP {e.response.status_code})"
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
