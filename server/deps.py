"""FastAPI dependencies: settings, database, bearer-token auth."""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status

from server.db import Database
from server.settings import Settings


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


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"}
    )


def require_token(request: Request) -> None:
    """Bearer-token auth, compared in constant time (PROMISES.md 12)."""
    header = request.headers.get("authorization")
    if header is None:
        raise _unauthorized("missing 'Authorization: Bearer <token>' header")
    scheme, _, value = header.partition(" ")
    value = value.strip()
    if scheme.lower() != "bearer" or not value:
        raise _unauthorized("malformed Authorization header; expected 'Bearer <token>'")
    expected: str = request.app.state.token
    if not secrets.compare_digest(value.encode("utf-8", "replace"), expected.encode()):
        raise _unauthorized("invalid token")
