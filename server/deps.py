"""FastAPI dependencies: settings, database, and the one token check of the service.

`token_problem` is the only place a request's token is compared with the API's
(`secrets.compare_digest`, docs/promises.md 12). The API under /api/v1 takes the
token only as `Authorization: Bearer`; the browser pages of server/live_proxy.py
also take the HttpOnly `rolah_token` cookie (set by `POST /api/v1/session`),
because a browser cannot put a header on a websocket or on a page it navigates to.
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from starlette.requests import HTTPConnection

from server.db import Database
from server.settings import Settings

COOKIE = "rolah_token"
"""The cookie that carries the token for the live view and the replay."""


def get_db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_data_root(request: Request) -> Path:
    root: Path = request.app.state.data_root
    return root


DbDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
DataRootDep = Annotated[Path, Depends(get_data_root)]


def unauthorized(detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"}
    )


def token_problem(conn: HTTPConnection, *, browser: bool = False) -> str | None:
    """Why `conn` does not carry the API token, or None when it does.

    An Authorization header, when present, decides alone. Otherwise a browser
    page (`browser=True`) may present the `rolah_token` cookie, or, from an old
    link, `?token=` (accepted, never written by the service, redacted from the
    logs by server/logs.py).
    """
    header = conn.headers.get("authorization")
    if header is not None:
        scheme, _, given = header.partition(" ")
        given = given.strip()
        if scheme.lower() != "bearer" or not given:
            return "malformed Authorization header; expected 'Bearer <token>'"
    elif browser:
        given = conn.cookies.get(COOKIE) or conn.query_params.get("token") or ""
        if not given:
            return "missing token: open this page from the dashboard, or send a bearer header"
    else:
        return "missing 'Authorization: Bearer <token>' header"
    expected: str = conn.app.state.token
    if not secrets.compare_digest(given.encode("utf-8", "replace"), expected.encode()):
        return "invalid token"
    return None


def require_token(request: Request) -> None:
    """The API's auth: a bearer header with the token, else 401 (docs/promises.md 12)."""
    problem = token_problem(request)
    if problem is not None:
        raise unauthorized(problem)
