"""`create_app(settings)`: the FastAPI app, its middleware, error handlers and reaper."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import OperationalError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocketClose

from server import __version__, jobqueue
from server.api import errors, public, router
from server.api_policies import router as policies_router
from server.api_studies import router as studies_router
from server.db import Database, is_transient, upgrade
from server.live_proxy import router as live_router
from server.live_proxy import session as session_router
from server.logs import install_redaction, quiet
from server.settings import Settings, ensure_token
from worker.rl.jsonsafe import json_safe

log = logging.getLogger("rolah.server")
FRONTEND = Path(__file__).resolve().parents[1] / "frontend_static"


class BodyLimit:
    """413 for request bodies over `max_bytes`, declared or streamed (docs/promises.md 14)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await self._too_large(scope, receive, send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise HTTPException(413, detail=self._detail())
            return message

        await self.app(scope, limited, send)

    def _detail(self) -> str:
        return f"request body larger than {self.max_bytes} bytes"

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse({"detail": self._detail()}, status_code=413)
        await response(scope, receive, send)


POLICY_VIOLATION = 1008
LIVE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "the viser page or a file of it", "content": {"*/*": {}}},
    303: {"description": "an old link's ?token= moved into the cookie, or playbackPath added"},
    **errors(400, 401, 404, 422, 502),
}
"""The live-view pages' statuses, for the OpenAPI schema (server/live_proxy.py)."""
WILDCARD_BINDS = frozenset({"0.0.0.0", "::", ""})
HOST_EXEMPT = frozenset({"/api/v1/health"})
"""Answered for any Host: it reads no job, and probes (containers, load balancers)
send an address of their own as Host. Everything else, dashboard included, is checked."""


def host_name(header: str) -> str:
    """The name in a Host header, lower case, without port or IPv6 brackets."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:].partition("]")[0]
    if header.count(":") == 1:
        header = header.partition(":")[0]
    return header.rstrip(".")


def allowed_hosts(settings: Settings) -> frozenset[str]:
    """ROLAH_ALLOWED_HOSTS, plus the bind address when it names one host."""
    names = {host_name(h) for h in settings.allowed_hosts}
    if settings.host not in WILDCARD_BINDS:
        names.add(host_name(settings.host))
    return frozenset(names)


class HostAllowlist:
    """400, or a closed websocket, for a Host not in `allowed` (docs/promises.md 12)."""

    def __init__(self, app: ASGIApp, allowed: frozenset[str]) -> None:
        self.app, self.allowed = app, allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope["path"] in HOST_EXEMPT:
            await self.app(scope, receive, send)
            return
        given = dict(scope["headers"]).get(b"host", b"").decode("latin-1")
        if "*" in self.allowed or host_name(given) in self.allowed:
            await self.app(scope, receive, send)
            return
        await self._refuse(scope, given)(scope, receive, send)

    @staticmethod
    def _refuse(scope: Scope, given: str) -> ASGIApp:
        if scope["type"] == "websocket":
            return WebSocketClose(POLICY_VIOLATION, "Host not allowed: see ROLAH_ALLOWED_HOSTS")
        shown = repr(given[:100]) if given else "(none)"
        detail = f"Host {shown} is not allowed; add it to ROLAH_ALLOWED_HOSTS (a JSON list)"
        return JSONResponse({"detail": detail}, status_code=400)


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


async def _method_not_allowed(request: Request, exc: Exception) -> JSONResponse:
    """405 with every method the path takes in `Allow` (RFC 9110 15.5.6).

    The dashboard's mount at `/` takes every path no route fully matches, so
    `PUT /api/v1/jobs` got its `Allow: GET, HEAD`; and Starlette's router lists
    only the first route of a path. Each method is tried against the routes
    instead (not the mount: a dashboard path keeps its own `Allow`).
    """
    assert isinstance(exc, StarletteHTTPException)
    routes = [r for r in request.app.router.routes if not isinstance(r, Mount)]

    def takes(method: str) -> bool:
        scope = {**request.scope, "method": method}
        return any(r.matches(scope)[0] == Match.FULL for r in routes)

    methods = [m for m in METHODS if takes(m)]
    allow = ", ".join(methods) or (exc.headers or {}).get("Allow", "")
    return JSONResponse({"detail": exc.detail}, status_code=405, headers={"Allow": allow})


class Dashboard(StaticFiles):
    """The dashboard's files, mounted at `/` after every route.

    The mount takes every path no route fully matches, so a GET of a POST-only
    route (`/api/v1/session`) would be a file lookup and a 404: it is a 405 instead,
    its `Allow` from _method_not_allowed.
    """

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            routes = [r for r in scope["app"].router.routes if not isinstance(r, Mount)]
            if any(r.matches(scope)[0] == Match.PARTIAL for r in routes):
                raise StarletteHTTPException(405)
        await super().__call__(scope, receive, send)


async def _db_busy(request: Request, exc: Exception) -> JSONResponse:
    """503 for a database busy (SQLite) or unreachable or timed out (PostgreSQL: a restart)."""
    if is_transient(exc):
        return JSONResponse(
            {"detail": "database busy; retry shortly"},
            status_code=503,
            headers={"Retry-After": "2"},
        )
    raise exc


async def _invalid_request(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = json_safe(jsonable_encoder(exc.errors()), nonfinite=str)  # NaN echoed as text
    return JSONResponse({"detail": errors}, status_code=422)


async def _reaper(db: Database, interval_s: float, lease_s: float) -> None:
    while True:
        await asyncio.sleep(interval_s)
        try:
            for r in await run_in_threadpool(functools.partial(jobqueue.reap, db, lease_s=lease_s)):
                log.warning("reaper: job %s attempt %s -> %s", r.job_id, r.attempt, r.new_status)
        except OperationalError as e:  # busy: try again next round
            log.warning("reaper: %s", e)


def create_app(settings: Settings | None = None, *, run_reaper: bool = True) -> FastAPI:
    """The API app. Migrates the database to head at startup and runs the lease reaper.

    It also puts the token redaction on the logs (server/logs.py), whoever runs it.
    """
    settings = settings or Settings()

    def migrate() -> None:
        with quiet("alembic"):  # its INFO lines say nothing a user needs at every start
            upgrade(db)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_redaction(app.state.token)  # again: the server may have set up its logging since
        await run_in_threadpool(migrate)
        task = (
            asyncio.create_task(_reaper(db, settings.reaper_interval_s, settings.lease_s))
            if run_reaper
            else None
        )
        yield
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        db.dispose()

    app = FastAPI(title="ROLAH job service", version=__version__, lifespan=lifespan)
    db = Database(settings.resolved_database_url, settings.busy_timeout_ms)
    app.state.settings, app.state.db = settings, db
    app.state.data_root = settings.ensure_data_dir()
    app.state.token = ensure_token(settings)
    install_redaction(app.state.token)
    app.include_router(public)
    app.include_router(router)
    app.include_router(policies_router)
    app.include_router(studies_router)
    app.include_router(session_router, responses=errors(400, 401, 503))
    app.include_router(live_router, responses=LIVE_RESPONSES)
    app.add_exception_handler(OperationalError, _db_busy)
    app.add_exception_handler(RequestValidationError, _invalid_request)
    app.add_exception_handler(405, _method_not_allowed)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key"],
        )
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(HostAllowlist, allowed=allowed_hosts(settings))  # outermost
    if FRONTEND.is_dir():  # the dashboard, last: every API and live route comes first
        app.mount("/", Dashboard(directory=FRONTEND, html=True), name="dashboard")
    return app
