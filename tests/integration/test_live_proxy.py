"""The live-view proxy: refuses requests and websockets without the token, relays with it.

The browser's way in is the cookie that `POST /api/v1/session` sets from a bearer
header (server/live_proxy.py); no URL carries the token.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update
from starlette.websockets import WebSocketDisconnect

from server import jobqueue
from server.app import create_app
from server.db import Database
from server.models import Job
from server.settings import Settings

TOKEN = "live-proxy-token-0123456789"


@pytest.fixture(scope="module")
def viser_port() -> Iterator[int]:
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.gui.add_markdown("hello from the live view")
    yield int(server.get_port())
    server.stop()


@pytest.fixture
def app_client(tmp_path: Path) -> Iterator[tuple[TestClient, Database]]:
    settings = Settings(
        data_dir=tmp_path / "data", token=TOKEN, live_view=False, allowed_hosts=["testserver"]
    )
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as c:
        yield c, app.state.db


def running_job(db: Database, port: int | None) -> int:
    job, _ = jobqueue.enqueue(db, "train", {"iterations": 1})
    claimed = jobqueue.claim(db, "test", 60.0)
    assert claimed is not None
    with db.write() as s:
        s.execute(update(Job).where(Job.id == job.id).values(live_port=port))
    return job.id


def bearer(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def ws_protocols() -> list[str]:
    import viser

    return [f"viser-v{viser.__version__}"]


@pytest.mark.promise(12)
def test_page_without_or_with_a_wrong_token_is_refused(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    assert client.get(f"/jobs/{job}/live/").status_code == 401
    assert client.get(f"/jobs/{job}/live/", headers=bearer("wrong")).status_code == 401
    assert client.get(f"/jobs/{job}/live/", headers={"Authorization": "Bearer "}).status_code == 401
    client.cookies.set("rolah_token", "wrong")
    assert client.get(f"/jobs/{job}/live/?token=nope").status_code == 401


@pytest.mark.promise(12)
def test_websocket_without_the_token_is_refused(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    url = f"/jobs/{job}/live/"
    with pytest.raises(WebSocketDisconnect) as refused, client.websocket_connect(url):
        pass
    assert refused.value.code == 1008


@pytest.mark.promise(12)
def test_websocket_from_another_origin_is_refused(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    headers = {**bearer(), "Origin": "http://evil.example"}
    url = f"/jobs/{job}/live/"
    with pytest.raises(WebSocketDisconnect), client.websocket_connect(url, headers=headers):
        pass


def test_page_is_proxied_with_the_token(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    r = client.get(f"/jobs/{job}/live/", headers=bearer())
    assert r.status_code == 200 and "<title>Viser</title>" in r.text
    assert r.headers["cache-control"] == "no-store"


def cookie_attributes(header: str) -> set[str]:
    return {part.strip().lower() for part in header.split(";")[1:]}


@pytest.mark.promise(12)
def test_the_session_sets_an_httponly_strict_cookie_for_the_pages(
    app_client: Any, viser_port: int
) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    assert client.post("/api/v1/session").status_code == 401
    assert client.post("/api/v1/session", headers=bearer("wrong")).status_code == 401
    assert "rolah_token" not in client.cookies
    r = client.post("/api/v1/session", headers=bearer())
    assert r.status_code == 204 and not r.content
    assert {"httponly", "samesite=strict", "path=/jobs"} <= cookie_attributes(
        r.headers["set-cookie"]
    )
    assert client.get(f"/jobs/{job}/live/").status_code == 200  # the cookie, no header
    assert client.get("/api/v1/jobs").status_code == 401  # the API takes the header only


def test_an_old_query_token_link_sets_the_cookie_and_redirects_without_it(
    app_client: Any, viser_port: int
) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    r = client.get(f"/jobs/{job}/live/?token={TOKEN}&x=1", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/jobs/{job}/live/?x=1"
    assert {"httponly", "samesite=strict", "path=/jobs"} <= cookie_attributes(
        r.headers["set-cookie"]
    )
    assert client.get(f"/jobs/{job}/live/").status_code == 200  # the cookie now


def test_both_checks_are_one_function(app_client: Any, viser_port: int) -> None:
    """The API's bearer check and the pages' check agree on the same header."""
    client, db = app_client
    job = running_job(db, viser_port)
    for header, ok in [(bearer(), True), (bearer("wrong"), False), ({"Authorization": "x"}, False)]:
        api = client.get(f"/api/v1/jobs/{job}", headers=header).status_code
        page = client.get(f"/jobs/{job}/live/", headers=header).status_code
        assert (api == 200, page == 200) == (ok, ok), header
    client.cookies.set("rolah_token", TOKEN)  # a cookie does not override a wrong header
    assert client.get(f"/jobs/{job}/live/", headers=bearer("wrong")).status_code == 401


def test_websocket_is_relayed_with_the_cookie(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, viser_port)
    client.cookies.set("rolah_token", TOKEN)
    with client.websocket_connect(f"/jobs/{job}/live/", subprotocols=ws_protocols()) as ws:
        assert ws.accepted_subprotocol == ws_protocols()[0]
        first = ws.receive()
    assert first.get("bytes")  # viser's msgpack state


def test_no_live_view_unless_running_with_a_port(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    job = running_job(db, None)
    assert client.get(f"/jobs/{job}/live/", headers=bearer()).status_code == 404
    assert client.get("/jobs/999/live/", headers=bearer()).status_code == 404
    queued, _ = jobqueue.enqueue(db, "train", {})
    assert client.get(f"/jobs/{queued.id}/live/", headers=bearer()).status_code == 404


def test_dashboard_is_served_at_the_root(app_client: Any) -> None:
    client, _ = app_client
    r = client.get("/")
    assert r.status_code == 200 and "ROLAH" in r.text


def test_the_api_says_whether_a_live_view_is_up(app_client: Any, viser_port: int) -> None:
    client, db = app_client
    up, down = running_job(db, viser_port), running_job(db, None)
    assert client.get(f"/api/v1/jobs/{up}/live").status_code == 401
    r = client.get(f"/api/v1/jobs/{up}/live", headers=bearer()).json()
    assert r == {"available": True, "url": f"/jobs/{up}/live/"}
    r = client.get(f"/api/v1/jobs/{down}/live", headers=bearer()).json()
    assert r == {"available": False, "url": None}


def test_a_remote_workers_port_is_never_tried_on_this_host(
    app_client: Any, viser_port: int
) -> None:
    """A job whose worker row names another host: its live_port is that host's, so without
    its tunnel the proxy refuses rather than reach whatever listens on that port here (a
    real viser here, in this test)."""
    client, db = app_client
    host = socket.gethostname()
    jobqueue.worker_seen(db, "here", hostname=host, pid=1, state="idle", job_id=None)
    jobqueue.worker_seen(db, "there", hostname="another-host", pid=1, state="idle", job_id=None)
    jobs = {}
    for worker in ("here", "there"):
        job, _ = jobqueue.enqueue(db, "train", {"iterations": 1})
        assert jobqueue.claim(db, worker, 60.0) is not None
        with db.write() as s:
            s.execute(update(Job).where(Job.id == job.id).values(live_port=viser_port))
        jobs[worker] = job.id
    assert client.get(f"/jobs/{jobs['here']}/live/", headers=bearer()).status_code == 200
    page = client.get(f"/jobs/{jobs['there']}/live/", headers=bearer())
    assert page.status_code == 502 and "another host" in page.json()["detail"]
    assert "hello from the live view" not in page.text
    url = f"/jobs/{jobs['there']}/live/"
    headers = {**bearer(), "Origin": "http://testserver"}
    socket_ = client.websocket_connect(url, headers=headers, subprotocols=ws_protocols())
    with pytest.raises(WebSocketDisconnect) as refused, socket_:
        pass
    assert refused.value.code == 1011
