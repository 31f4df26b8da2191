"""Host allowlist and CORS (docs/promises.md, promise 12): a foreign Host or Origin gets nothing."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.types import Message, Receive, Scope, Send
from starlette.websockets import WebSocketDisconnect

from server.app import HostAllowlist, allowed_hosts, create_app
from server.settings import Settings
from tests.helpers.api import TINY_TRAIN, TOKEN, submit_train

JOBS = "/api/v1/jobs"
EVIL = "https://evil.example"
OK = "https://ok.example"


@contextlib.contextmanager
def app_client(tmp_path: Path, base_url: str = "http://testserver", **kw: Any) -> Iterator[Any]:
    """A TestClient on an app built from `kw`, with the bearer token set."""
    settings = Settings(data_dir=tmp_path / "data", token=TOKEN, **kw)
    with TestClient(create_app(settings, run_reaper=False), base_url=base_url) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        yield c


@pytest.fixture
def no_env_hosts(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests of the defaults must not see a ROLAH_ALLOWED_HOSTS of the caller's shell."""
    monkeypatch.delenv("ROLAH_ALLOWED_HOSTS", raising=False)


def job_count(client: TestClient) -> int:
    r = client.get(JOBS)
    assert r.status_code == 200, r.text
    count: int = r.json()["count"]
    return count


# --- Host -------------------------------------------------------------------------------


@pytest.mark.promise(12)
def test_foreign_host_is_400_naming_the_setting_and_stores_nothing(client):
    submit_train(client)
    body = {"kind": "train", "config": TINY_TRAIN}
    r = client.post(JOBS, json=body, headers={"Host": "evil.example"})
    assert r.status_code == 400
    detail = r.json()["detail"]
    assert "evil.example" in detail and "not allowed" in detail
    assert "ROLAH_ALLOWED_HOSTS" in detail
    assert job_count(client) == 1


@pytest.mark.promise(12)
@pytest.mark.parametrize("host", ["127.0.0.1:8000", "localhost", "[::1]:8000", "LOCALHOST."])
def test_the_default_allowlist_takes_the_loopback_names(tmp_path, no_env_hosts, host):
    with app_client(tmp_path) as c:
        assert c.get(JOBS, headers={"Host": host}).status_code == 200


@pytest.mark.promise(12)
def test_the_default_allowlist_refuses_the_testclient_host(tmp_path, no_env_hosts):
    """Proof that the fixtures' "testserver" is theirs, not production's."""
    with app_client(tmp_path) as c:
        r = c.get(JOBS)
    assert r.status_code == 400 and "testserver" in r.json()["detail"]


@pytest.mark.promise(12)
def test_missing_host_is_400_and_never_reaches_the_app():
    """httpx always sends a Host, so this speaks ASGI to the middleware itself."""
    reached: list[Scope] = []

    async def inner(scope: Scope, receive: Receive, send: Send) -> None:
        reached.append(scope)

    sent: list[Message] = []

    async def send(message: Message) -> None:
        sent.append(message)

    async def receive() -> Message:
        return {"type": "http.request", "body": b""}

    scope = {"type": "http", "method": "GET", "path": JOBS, "headers": [], "query_string": b""}
    asyncio.run(HostAllowlist(inner, frozenset({"localhost"}))(scope, receive, send))
    assert not reached
    assert sent[0]["status"] == 400 and b"(none)" in sent[1]["body"]


@pytest.mark.promise(12)
def test_websocket_with_a_foreign_host_is_closed(client):
    job = submit_train(client)["id"]
    url = f"/jobs/{job}/live/?token={TOKEN}"
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect(url, headers={"Host": "evil.example"}),
    ):
        pass
    assert refused.value.code == 1008 and "ROLAH_ALLOWED_HOSTS" in refused.value.reason
    with pytest.raises(WebSocketDisconnect) as good, client.websocket_connect(url):
        pass
    assert good.value.reason == "no live view"  # past the Host check, refused by the route


@pytest.mark.promise(12)
def test_the_allowlist_is_read_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ROLAH_ALLOWED_HOSTS", '["api.example", "[::1]"]')
    with app_client(tmp_path) as c:
        assert c.get(JOBS, headers={"Host": "api.example:8443"}).status_code == 200
        assert c.get(JOBS, headers={"Host": "[::1]:8000"}).status_code == 200
        assert c.get(JOBS, headers={"Host": "127.0.0.1"}).status_code == 200  # the bind host
        assert c.get(JOBS, headers={"Host": "localhost"}).status_code == 400  # list replaced
        assert c.get(JOBS).status_code == 400


@pytest.mark.promise(12)
def test_the_bind_address_is_allowed_unless_a_wildcard(tmp_path, no_env_hosts):
    assert "10.1.2.3" in allowed_hosts(Settings(host="10.1.2.3"))
    assert {"0.0.0.0", "::"}.isdisjoint(allowed_hosts(Settings(host="0.0.0.0")))
    assert "::" not in allowed_hosts(Settings(host="::"))
    with app_client(tmp_path, host="10.1.2.3") as c:
        assert c.get(JOBS, headers={"Host": "10.1.2.3:8000"}).status_code == 200


@pytest.mark.promise(12)
def test_a_star_allows_any_host(tmp_path):
    with app_client(tmp_path, allowed_hosts=["*"]) as c:
        assert c.get(JOBS, headers={"Host": "evil.example"}).status_code == 200


@pytest.mark.promise(12)
def test_health_is_exempt_and_the_dashboard_is_not(client):
    foreign = {"Host": "evil.example"}
    assert client.get("/api/v1/health", headers=foreign).status_code == 200
    assert client.get("/", headers=foreign).status_code == 400
    assert client.get("/openapi.json", headers=foreign).status_code == 400


# --- methods (found by tests/integration/test_api_fuzz.py) -----------------------------


def test_a_wrong_method_is_405_allowing_every_method_of_the_path(client):
    """Was `Allow: GET, HEAD`: the dashboard mount at / answered for the API routes."""
    r = client.request("PUT", JOBS)
    assert r.status_code == 405 and r.headers["allow"] == "GET, POST"
    r = client.delete(f"{JOBS}/1/cancel")
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    assert client.post("/").headers["allow"] == "GET, HEAD"  # the dashboard's own
    assert client.get("/").status_code == 200  # which still answers at /


# --- CORS -------------------------------------------------------------------------------


def preflight(client: TestClient, origin: str) -> Any:
    headers = {
        "Origin": origin,
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "authorization, content-type",
    }
    return client.options(JOBS, headers=headers)


@pytest.mark.promise(12)
def test_no_cors_origins_by_default(client):
    r = client.get(JOBS, headers={"Origin": EVIL})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    r = preflight(client, EVIL)
    assert r.status_code == 405 and "access-control-allow-origin" not in r.headers


@pytest.mark.promise(12)
def test_a_configured_origin_is_allowed_and_no_other(tmp_path):
    with app_client(tmp_path, allowed_hosts=["testserver"], cors_origins=[OK]) as c:
        r = c.get(JOBS, headers={"Origin": OK})
        assert r.headers["access-control-allow-origin"] == OK
        r = preflight(c, OK)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == OK
        assert "POST" in r.headers["access-control-allow-methods"]
        r = c.get(JOBS, headers={"Origin": EVIL})
        assert "access-control-allow-origin" not in r.headers
        r = preflight(c, EVIL)
        assert r.status_code == 400 and "access-control-allow-origin" not in r.headers


def test_a_nul_character_in_a_stored_name_is_a_422_naming_it(client) -> None:
    """PostgreSQL's text columns refuse NUL (a 500 there before); both backends refuse it."""
    from tests.helpers.configs import TINY_TRAIN

    body = {"kind": "train", "name": "a\x00b", "config": TINY_TRAIN}
    r = client.post("/api/v1/jobs", json=body)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "train", "name"]
    assert client.get("/api/v1/jobs").json()["count"] == 0
