"""Each running job's viser live view, proxied at /jobs/{id}/live/ behind the API token.

The viser server of a job listens on 127.0.0.1 at the port stored on its row
(`jobs.live_port`); the browser only ever talks to the API's port. A browser
cannot put an Authorization header on a websocket or on a page it opens, so
the dashboard first calls `POST /api/v1/session` with its bearer header; the
answer sets the `rolah_token` cookie (HttpOnly, SameSite=Strict, Path=/jobs),
which the pages here and their websockets then carry. No page puts the token
in a URL. A `?token=` from an old link is still accepted once: the answer sets
the cookie and redirects to the same address without it, and server/logs.py
redacts it from the access log. The check is server/deps.py's `token_problem`
(constant time); websockets from another origin are refused (docs/promises.md 12).

A job whose worker runs on another host has no port here: its worker attaches a tunnel
(server/live_tunnel.py) and the job's pages and websockets go over it instead, after the
same checks.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from pathlib import Path
from typing import Annotated
from urllib.parse import urlencode, urlsplit

import httpx
import websockets
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, RedirectResponse, Response
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection
from starlette.websockets import WebSocketDisconnect

from server.db import Database
from server.deps import COOKIE, require_token, token_problem, unauthorized
from server.files import FileMismatch, UnsafePath, verified_file
from server.live_frames import MAX_MESSAGE, TunnelClosed
from server.live_tunnel import Tunnel, attach, current
from server.models import Artifact, Job, JobStatus, Worker

RECORDING = "rollout.viser"
POLICY_VIOLATION = 1008
JobId = Annotated[int, PathParam(ge=1, le=2**63 - 1)]

COOKIE_PATH = "/jobs"
"""The cookie goes to the live views and replays only, never to /api/v1 (bearer only)."""

router = APIRouter(tags=["live view"])
session = APIRouter(prefix="/api/v1", tags=["service"], dependencies=[Depends(require_token)])


def set_token_cookie(response: Response, request: Request) -> None:
    response.set_cookie(
        COOKIE,
        request.app.state.token,
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
        path=COOKIE_PATH,
    )


@session.post("/session", status_code=204, response_class=Response, summary="Browser session")
def open_session(request: Request) -> Response:
    """Set the `rolah_token` cookie (HttpOnly, SameSite=Strict, Path=/jobs) for the live views.

    The dashboard calls this with its bearer header before it links to a live
    view or a replay, so that no URL carries the token.
    """
    response = Response(status_code=204)
    set_token_cookie(response, request)
    return response


def authorized(conn: HTTPConnection) -> bool:
    return token_problem(conn, browser=True) is None


def same_origin(conn: HTTPConnection) -> bool:
    """No Origin header (not a browser), or one naming this host."""
    origin = conn.headers.get("origin")
    return origin is None or urlsplit(origin).netloc == conn.headers.get("host")


def live_job(db: Database, job_id: int) -> Job:
    """The job, running with a live view; 404 when it has none running."""
    with db.read() as s:
        job = s.get(Job, job_id)
    if job is None:
        raise HTTPException(404, detail=f"no job {job_id}")
    if job.status != JobStatus.running or job.live_port is None:
        raise HTTPException(404, detail=f"job {job_id} has no live view (status {job.status})")
    return job


def local_port(db: Database, job: Job) -> int | None:
    """The job's viser port on this host's loopback; None when its worker runs on another
    host (that port number is the other machine's: it names nothing here, or something
    else), so only the worker's tunnel may serve it."""
    with db.read() as s:
        worker = s.get(Worker, job.worker_id) if job.worker_id else None
    if worker is not None and worker.hostname != socket.gethostname():
        return None
    return job.live_port


def check(request: Request) -> None:
    """401, saying why, unless the request carries the token (header or cookie)."""
    problem = token_problem(request, browser=True)
    if problem is not None:
        raise unauthorized(f"the live view needs the API token: {problem}")


def _strip_token(request: Request) -> RedirectResponse:
    """An old `?token=` link: set the cookie, redirect to the same address without it."""
    rest = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
    url = request.url.path + (f"?{urlencode(rest)}" if rest else "")
    response = RedirectResponse(url, status_code=303)
    set_token_cookie(response, request)
    return response


@router.get("/jobs/{job_id}/live", include_in_schema=False)
def live_root(job_id: JobId, request: Request) -> RedirectResponse:
    query = f"?{request.url.query}" if request.url.query else ""
    return RedirectResponse(f"/jobs/{job_id}/live/{query}", status_code=307)


@router.get("/jobs/{job_id}/live/{path:path}", summary="A running job's viser page")
async def live_page(job_id: JobId, path: str, request: Request) -> Response:
    """The job's viser page and its files (token as bearer header or cookie)."""
    check(request)
    if "token" in request.query_params:
        return _strip_token(request)
    job = await run_in_threadpool(live_job, request.app.state.db, job_id)
    tunnel = current(request.app, job)
    try:
        if tunnel is not None:
            status, kind, body = await tunnel.fetch(path)
        else:
            port = await run_in_threadpool(local_port, request.app.state.db, job)
            if port is None:
                raise TunnelClosed("its worker is on another host and has no tunnel attached")
            status, kind, body = await _fetch_local(port, path)
    except (httpx.HTTPError, TunnelClosed) as e:
        raise HTTPException(502, detail=f"job {job_id}: live view unreachable ({e})") from e
    headers = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}
    kind = kind or "application/octet-stream"
    return Response(body, status_code=status, media_type=kind, headers=headers)


async def _fetch_local(port: int, path: str) -> tuple[int, str, bytes]:
    async with httpx.AsyncClient(timeout=10) as client:
        r = await client.get(
            f"http://127.0.0.1:{port}/{path}", headers={"Accept-Encoding": "identity"}
        )
    return r.status_code, r.headers.get("content-type", ""), r.content


@router.websocket("/jobs/{job_id}/live")
@router.websocket("/jobs/{job_id}/live/{path:path}")
async def live_socket(websocket: WebSocket, job_id: JobId, path: str = "") -> None:
    """Relay the job's viser websocket, both ways, after the same token check."""
    if not authorized(websocket) or not same_origin(websocket):
        await websocket.close(code=POLICY_VIOLATION)
        return
    try:
        job = await run_in_threadpool(live_job, websocket.app.state.db, job_id)
    except HTTPException:
        await websocket.close(code=POLICY_VIOLATION, reason="no live view")
        return
    protocols = websocket.scope.get("subprotocols") or []
    tunnel = current(websocket.app, job)
    if tunnel is not None:
        await _tunnel_socket(websocket, tunnel, path, protocols)
        return
    port = await run_in_threadpool(local_port, websocket.app.state.db, job)
    if port is None:
        await websocket.close(code=1011, reason="live view not attached (worker on another host)")
        return
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{port}/",
            subprotocols=protocols,
            max_size=MAX_MESSAGE,
            compression=None,
            open_timeout=10,
        )
    except (OSError, TimeoutError, websockets.InvalidHandshake):
        await websocket.close(code=1011, reason="live view unreachable")
        return
    async with upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        await _relay(websocket, upstream)


async def _tunnel_socket(
    websocket: WebSocket, tunnel: Tunnel, path: str, protocols: list[str]
) -> None:
    try:
        channel, subprotocol = await tunnel.open(path, protocols)
    except TunnelClosed:
        await websocket.close(code=1011, reason="live view unreachable")
        return
    await websocket.accept(subprotocol=subprotocol)
    await tunnel.relay(websocket, channel)


@router.websocket("/api/v1/jobs/{job_id}/live/tunnel")
async def live_tunnel(websocket: WebSocket, job_id: JobId) -> None:
    """A worker on another host attaches its job's live view (server/live_tunnel.py)."""
    await attach(websocket, job_id)


async def _to_upstream(websocket: WebSocket, upstream: websockets.ClientConnection) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        data = message.get("bytes")
        await upstream.send(data if data is not None else message.get("text") or "")


async def _to_browser(websocket: WebSocket, upstream: websockets.ClientConnection) -> None:
    async for data in upstream:
        if isinstance(data, bytes):
            await websocket.send_bytes(data)
        else:
            await websocket.send_text(data)


async def _relay(websocket: WebSocket, upstream: websockets.ClientConnection) -> None:
    tasks = [
        asyncio.create_task(_to_upstream(websocket, upstream)),
        asyncio.create_task(_to_browser(websocket, upstream)),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(
                asyncio.CancelledError,
                WebSocketDisconnect,
                websockets.ConnectionClosed,
                RuntimeError,
            ):
                await task
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close()


# --- a finished job: its .viser recording in the stock viser client ----------------------


def viser_client_page() -> Path:
    import viser

    return Path(viser.__file__).parent / "client" / "build" / "index.html"


def recording_artifact(db: Database, job_id: int) -> Artifact:
    with db.read() as s:
        row = s.scalars(
            select(Artifact).where(Artifact.job_id == job_id, Artifact.name == RECORDING)
        ).first()
    if row is None:
        raise HTTPException(404, detail=f"job {job_id} has no {RECORDING} recording")
    return row


@router.get("/jobs/{job_id}/replay/", summary="A job's last rollout, replayed by viser")
def replay_page(job_id: JobId, request: Request) -> Response:
    """The stock viser client, playing the job's rollout.viser (same token rules)."""
    check(request)
    if "token" in request.query_params:
        return _strip_token(request)
    recording_artifact(request.app.state.db, job_id)
    if "playbackPath" not in request.query_params:
        target = f"/jobs/{job_id}/replay/?playbackPath=/jobs/{job_id}/replay/{RECORDING}"
        return RedirectResponse(target, status_code=303)
    return FileResponse(viser_client_page(), media_type="text/html")


@router.get(f"/jobs/{{job_id}}/replay/{RECORDING}", include_in_schema=False)
def replay_recording(job_id: JobId, request: Request) -> FileResponse:
    check(request)
    row = recording_artifact(request.app.state.db, job_id)
    try:
        path = verified_file(request.app.state.data_root, row.path, row.size, row.sha256)
    except (UnsafePath, FileMismatch) as e:
        raise HTTPException(410, detail=f"recording unavailable: {e}") from e
    return FileResponse(path, media_type="application/octet-stream")
