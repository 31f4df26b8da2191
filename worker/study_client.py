"""`rolah study submit`: send a study spec to a server's POST /api/v1/studies (stdlib HTTP).

The token: ROLAH_TOKEN, else the file --token-file names (default ./rolah-data/token, where
`rolah serve` writes it); never a flag's value, which other users could read in `ps`.
"""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

TERMINAL = ("succeeded", "failed", "cancelled")


class SubmitError(RuntimeError):
    """The server refused the study or could not be reached; the message says why."""


def read_token(token_file: str) -> str:
    token = os.environ.get("ROLAH_TOKEN")
    if token:
        return token.strip()
    try:
        return Path(token_file).read_text().strip()
    except OSError as exc:
        raise SubmitError(
            f"--token-file: cannot read {token_file} ({exc.strerror}); set ROLAH_TOKEN or "
            "point --token-file at the server's DATA_DIR/token"
        ) from None


def _request(server: str, token: str, method: str, path: str, body: Any = None) -> dict[str, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        server.rstrip("/") + path,
        data=data,
        method=method,
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            result: dict[str, Any] = json.loads(r.read())
            return result
    except urllib.error.HTTPError as exc:
        raise SubmitError(f"{method} {path}: {exc.code}: {_detail(exc)}") from None
    except urllib.error.URLError as exc:
        raise SubmitError(f"--server: cannot reach {server}: {exc.reason}") from None


def _detail(exc: urllib.error.HTTPError) -> str:
    try:
        detail = json.loads(exc.read()).get("detail")
    except (ValueError, AttributeError):
        return exc.reason
    if isinstance(detail, list):  # a 422's field errors: "loc: msg"
        return "; ".join(
            ".".join(str(p) for p in d.get("loc", [])[1:]) + f": {d.get('msg')}" for d in detail
        )
    return str(detail)


def submit(server: str, token: str, spec: dict[str, Any]) -> dict[str, Any]:
    return _request(server, token, "POST", "/api/v1/studies", spec)


def wait(server: str, token: str, study_id: int, poll_s: float = 2.0) -> dict[str, Any]:
    """Poll until every job of the study has ended; prints progress lines."""
    last = None
    while True:
        study = _request(server, token, "GET", f"/api/v1/studies/{study_id}")
        p = study["progress"]
        line = f"study {study_id}: {study['status']}, {p['done']}/{p['steps']} steps done"
        if line != last:
            print(line, flush=True)
            last = line
        if study["status"] in TERMINAL:
            return study
        time.sleep(poll_s)
