"""The jobs routes, one test per outcome, and the bad inputs of docs/promises.md.

Numbers, bodies, auth.
"""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from server import jobqueue
from server.models import Job
from tests.helpers.api import TINY_TRAIN, TOKEN, fake_checkpoint, submit_train

JOBS = "/api/v1/jobs"


def _count_jobs(db) -> int:
    with db.read() as s:
        return s.scalar(select(func.count()).select_from(Job)) or 0


# --- submit -----------------------------------------------------------------------------


def test_submit_train_returns_201_with_the_job(client):
    job = submit_train(client, seed=7)
    assert job["status"] == "queued" and job["kind"] == "train" and job["attempt"] == 0
    assert job["spec"]["seed"] == 7 and job["spec"]["hidden_sizes"] == [16, 16]
    assert job["progress"] == {"iteration": 0, "total": 4, "fraction": 0.0}


def test_submit_train_defaults_are_the_papers(client):
    r = client.post(JOBS, json={"kind": "train"})
    assert r.status_code == 201, r.text
    spec = r.json()["spec"]
    assert (spec["herd_size"], spec["worst_k"], spec["iterations"]) == (10, 3, 500)
    assert spec["hidden_sizes"] == [256, 256, 256] and "num_procs" not in spec


BAD_NUMBERS = [
    ("iterations", 10**12),
    ("iterations", -1),
    ("iterations", "1e3"),
    ("iterations", True),
    ("iterations", 1.5),
    ("batch_size", 0),
    ("seed", 2**64),
    ("worst_k", 0),
    ("herd_size", 65),
    ("hidden_sizes", [16] * 9),
    ("hidden_sizes", [0]),
    ("max_force", True),
    ("gamma", 1.5),
]


@pytest.mark.promise(14)
@pytest.mark.parametrize(("field", "value"), BAD_NUMBERS)
def test_bad_numbers_are_422_naming_the_field(client, db, field, value):
    r = client.post(JOBS, json={"kind": "train", "config": {**TINY_TRAIN, field: value}})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])
    assert _count_jobs(db) == 0


@pytest.mark.promise(14)
@pytest.mark.parametrize("literal", ["1e309", "NaN", "Infinity", "-1e309"])
@pytest.mark.parametrize("field", ["max_force", "iterations"])
def test_non_finite_numbers_are_422(client, db, literal, field):
    body = json.dumps({"kind": "train", "config": {"env_id": "Hopper-v5"}})
    body = body[:-2] + f', "{field}": {literal}}}}}'
    r = client.post(JOBS, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])
    assert _count_jobs(db) == 0


@pytest.mark.promise(14)
def test_worst_k_above_herd_size_is_422_naming_worst_k(client, db):
    r = client.post(JOBS, json={"kind": "train", "config": {**TINY_TRAIN, "worst_k": 3}})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "config", "worst_k"]
    assert "herd_size" in r.json()["detail"][0]["msg"]


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"env_id": "../../x.xml"}, "env_id"),
        ({"env_id": "Nope-v5"}, "env_id"),
        ({"adversary_bodies": ["wing"]}, "adversary_bodies"),
        ({"adversary_bodies": ["../torso"]}, "adversary_bodies"),
        ({"method": "bogus"}, "method"),
        ({"optimizer": "sgd"}, "optimizer"),
        ({"surprise": 1}, "surprise"),
    ],
)
@pytest.mark.promise(14)
def test_bad_bodies_are_422_naming_the_field(client, db, config, field):
    r = client.post(JOBS, json={"kind": "train", "config": {**TINY_TRAIN, **config}})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])
    assert _count_jobs(db) == 0


@pytest.mark.promise(14)
def test_unknown_top_level_field_and_kind_are_422(client):
    r = client.post(JOBS, json={"kind": "train", "extra": 1})
    assert r.status_code == 422 and "extra" in r.text
    r = client.post(JOBS, json={"kind": "dance"})
    assert r.status_code == 422 and "kind" in r.text


@pytest.mark.promise(14)
def test_deeply_nested_json_is_a_4xx(client, db):
    body = "[" * 10_000 + "]" * 10_000
    r = client.post(JOBS, content=body, headers={"Content-Type": "application/json"})
    assert 400 <= r.status_code < 500
    assert _count_jobs(db) == 0


@pytest.mark.promise(14)
def test_body_over_the_cap_is_413(client, db):
    big = b'{"kind": "train", "name": "' + b"x" * 200_000 + b'"}'
    r = client.post(JOBS, content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "larger than" in r.json()["detail"]

    def chunks():  # no Content-Length: counted while streaming
        yield b'{"kind": "train", "name": "'
        for _ in range(20):
            yield b"x" * 10_000
        yield b'"}'

    r = client.post(JOBS, content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert _count_jobs(db) == 0


@pytest.mark.promise(14)
def test_queue_cap_is_429(client, settings):
    for _ in range(settings.max_queued_jobs):
        submit_train(client)
    r = client.post(JOBS, json={"kind": "train", "config": TINY_TRAIN})
    assert r.status_code == 429 and "limit" in r.json()["detail"]
    assert r.headers["Retry-After"]


@pytest.mark.promise(7)
def test_idempotency_key_replays_and_conflicts(client, db):
    body = {"kind": "train", "config": TINY_TRAIN}
    first = client.post(JOBS, json=body, headers={"Idempotency-Key": "abc"})
    again = client.post(JOBS, json=body, headers={"Idempotency-Key": "abc"})
    assert first.status_code == 201 and again.status_code == 200
    assert again.json()["id"] == first.json()["id"]
    other = client.post(JOBS, json={**body, "name": "x"}, headers={"Idempotency-Key": "abc"})
    assert other.status_code == 422 and "Idempotency-Key" in other.json()["detail"]
    assert _count_jobs(db) == 1


def test_submit_evaluate_of_a_checkpoint(client, db, settings):
    train = submit_train(client)
    _, checkpoint_id = fake_checkpoint(db, settings, train["id"], 2)
    body = {"kind": "evaluate", "checkpoint_id": checkpoint_id, "tests": {"episodes": 3}}
    r = client.post(JOBS, json=body)
    assert r.status_code == 201, r.text
    spec = r.json()["spec"]
    assert (spec["checkpoint_id"], spec["source_job_id"], spec["source_iteration"]) == (
        checkpoint_id,
        train["id"],
        2,
    )
    assert spec["tests"]["episodes"] == 3 and spec["tests"]["grid"]  # defaults stored
    body["cross_herd_checkpoint_id"] = checkpoint_id
    r = client.post(JOBS, json={**body, "tests": {"grid": None}})
    assert r.status_code == 201, r.text
    assert r.json()["spec"]["tests"]["grid"] is None
    assert r.json()["spec"]["cross_herd_checkpoint_id"] == checkpoint_id


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"checkpoint_id": 999}, "checkpoint_id"),
        ({"checkpoint_id": "../../etc/passwd"}, "checkpoint_id"),
        ({"checkpoint_id": 1, "tests": {"episodes": 0}}, "episodes"),
        ({"checkpoint_id": 1, "tests": {"episodes": 10**6}}, "episodes"),
        ({"checkpoint_id": 1, "tests": {"worst_adversary_seeds": 101}}, "worst_adversary_seeds"),
        ({"checkpoint_id": 1, "tests": {"noise": 11.0}}, "noise"),
        ({"checkpoint_id": 1, "tests": {"grid": "../../x"}}, "grid"),
        ({"checkpoint_id": 1, "tests": {"bogus": 1}}, "bogus"),
        ({"checkpoint_id": 1, "tests": {"grid": "mass=2:1"}}, "grid"),
        ({"checkpoint_id": 1, "tests": {"grid": "size=1:2:3"}}, "grid"),
        ({"checkpoint_id": 1, "tests": {"cross_herd": "/etc/passwd"}}, "cross_herd"),
        ({"checkpoint_id": 1, "cross_herd_checkpoint_id": 999}, "cross_herd_checkpoint_id"),
        ({"checkpoint_id": 1, "tests": {"random_adversary": 1}}, "random_adversary"),
        ({"checkpoint_id": 1, "path": "/etc/passwd"}, "path"),
    ],
)
@pytest.mark.promise(14)
def test_bad_evaluate_specs_are_422(client, db, settings, body, field):
    train = submit_train(client)
    fake_checkpoint(db, settings, train["id"], 1)  # checkpoint id 1 exists
    r = client.post(JOBS, json={"kind": "evaluate", **body})
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["detail"])


# --- read, list, cancel -----------------------------------------------------------------


def test_get_job_and_404(client):
    job = submit_train(client)
    r = client.get(f"{JOBS}/{job['id']}")
    assert r.status_code == 200 and r.json()["id"] == job["id"]
    r = client.get(f"{JOBS}/999")
    assert r.status_code == 404 and "999" in r.json()["detail"]
    assert client.get(f"{JOBS}/abc").status_code == 422


def test_list_filters_and_paginates(client, db):
    ids = [submit_train(client)["id"] for _ in range(5)]
    jobqueue.request_cancel(db, ids[0])
    r = client.get(JOBS, params={"limit": 2, "offset": 1})
    page = r.json()
    assert page["count"] == 5 and [j["id"] for j in page["items"]] == [ids[3], ids[2]]
    r = client.get(JOBS, params={"status": "cancelled"})
    assert [j["id"] for j in r.json()["items"]] == [ids[0]]
    assert client.get(JOBS, params={"status": "bogus"}).status_code == 422
    assert client.get(JOBS, params={"limit": 10_000}).status_code == 422


@pytest.mark.promise(6)
def test_cancel_queued_job(client):
    job = submit_train(client)
    r = client.post(f"{JOBS}/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"


@pytest.mark.promise(6)
def test_cancel_running_job_sets_the_flag(client, db):
    job = submit_train(client)
    jobqueue.claim(db, "w", 60.0)
    r = client.post(f"{JOBS}/{job['id']}/cancel")
    assert r.status_code == 200
    assert r.json()["status"] == "running" and r.json()["cancel_requested"] is True


def test_cancel_finished_is_409_and_missing_404(client):
    job = submit_train(client)
    client.post(f"{JOBS}/{job['id']}/cancel")
    r = client.post(f"{JOBS}/{job['id']}/cancel")
    assert r.status_code == 409 and "cancelled" in r.json()["detail"]
    assert client.post(f"{JOBS}/999/cancel").status_code == 404


def test_events_list_transitions(client):
    job = submit_train(client)
    client.post(f"{JOBS}/{job['id']}/cancel")
    events = client.get(f"{JOBS}/{job['id']}/events").json()
    assert [e["to_status"] for e in events] == ["queued", "cancelled"]
    assert client.get(f"{JOBS}/999/events").status_code == 404


def _claim(db):
    claimed = jobqueue.claim(db, "w", 60.0)
    assert claimed is not None
    return claimed[0]


def test_metrics_after_step(client, db):
    job = submit_train(client)
    lease = _claim(db)
    for i in range(1, 6):
        jobqueue.record_metric(db, lease, i, {"iteration": i, "undisturbed_return": float(i)})
    r = client.get(f"{JOBS}/{job['id']}/metrics", params={"after": 2, "limit": 2})
    body = r.json()
    assert [m["iteration"] for m in body["items"]] == [3, 4] and body["next_after"] == 4
    assert body["items"][0]["data"]["undisturbed_return"] == 3.0
    empty = client.get(f"{JOBS}/{job['id']}/metrics", params={"after": 5}).json()
    assert empty == {"items": [], "next_after": None}
    assert client.get(f"{JOBS}/{job['id']}/metrics", params={"after": -1}).status_code == 422
    assert client.get(f"{JOBS}/999/metrics").status_code == 404


def test_progress_follows_metrics(client, db):
    job = submit_train(client)
    lease = _claim(db)
    jobqueue.record_metric(db, lease, 1, {})
    assert client.get(f"{JOBS}/{job['id']}").json()["progress"]["fraction"] == 0.25


# --- health, workers, auth --------------------------------------------------------------


def test_health_needs_no_token(client):
    r = client.get("/api/v1/health", headers={"Authorization": ""})
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_workers_lists_heartbeats(client, db):
    jobqueue.worker_seen(db, "w1", hostname="h", pid=123, state="idle", job_id=None)
    (w,) = client.get("/api/v1/workers").json()
    assert (w["id"], w["pid"], w["alive"]) == ("w1", 123, True)


ROUTES = [
    ("GET", "/api/v1/jobs"),
    ("POST", "/api/v1/jobs"),
    ("GET", "/api/v1/jobs/1"),
    ("POST", "/api/v1/jobs/1/cancel"),
    ("GET", "/api/v1/jobs/1/events"),
    ("GET", "/api/v1/jobs/1/metrics"),
    ("GET", "/api/v1/jobs/1/checkpoints"),
    ("GET", "/api/v1/jobs/1/checkpoints/latest"),
    ("GET", "/api/v1/jobs/1/checkpoints/1"),
    ("GET", "/api/v1/jobs/1/artifacts"),
    ("GET", "/api/v1/jobs/1/artifacts/1"),
    ("GET", "/api/v1/workers"),
    ("GET", "/api/v1/policies"),
    ("POST", "/api/v1/policies"),
    ("GET", "/api/v1/policies/" + "0" * 64),
    ("GET", "/api/v1/studies"),
    ("POST", "/api/v1/studies"),
    ("GET", "/api/v1/studies/1"),
    ("POST", "/api/v1/studies/1/cancel"),
    ("GET", "/api/v1/studies/1/report"),
    ("GET", "/api/v1/studies/1/report/files/report.md"),
    ("POST", "/api/v1/session"),
    ("GET", "/api/v1/jobs/1/live"),
    ("GET", "/jobs/1/live"),
    ("GET", "/jobs/1/live/"),
    ("GET", "/jobs/1/replay/"),
    ("GET", "/jobs/1/replay/rollout.viser"),
]
PUBLIC_PATHS = {"/api/v1/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
"""Routes that read no job: the only ones open without the token."""
BAD_AUTH: dict[str, str | bytes | None] = {
    "missing": None,
    "empty bearer": "Bearer ",
    "wrong token": "Bearer wrong-token",
    "wrong scheme": f"Basic {TOKEN}",
    "token prefix": f"Bearer {TOKEN[:-1]}",
    "non-ascii": "Bearer tökén".encode("latin-1"),
}


@pytest.mark.promise(12)
@pytest.mark.parametrize(("method", "path"), ROUTES)
@pytest.mark.parametrize("case", list(BAD_AUTH))
def test_every_route_needs_the_token(client, db, method, path, case):
    submit_train(client)
    headers = {} if BAD_AUTH[case] is None else {"Authorization": BAD_AUTH[case]}
    client.headers.pop("Authorization")
    r = client.request(method, path, headers=headers, json={"kind": "train"})
    assert r.status_code == 401, (case, r.text)
    assert r.headers["WWW-Authenticate"] == "Bearer"
    assert r.json()["detail"]
    assert _count_jobs(db) == 1


@pytest.mark.promise(12)
def test_the_auth_test_covers_every_http_route_of_the_app(client):
    """A new route must join ROUTES (and so be checked for the token) or PUBLIC_PATHS."""
    from starlette.routing import Match

    uncovered, checked = [], 0
    for route in _http_routes(client.app.routes):
        if route.path in PUBLIC_PATHS:
            continue
        checked += 1
        for method in sorted(route.methods or ()):
            if method == "HEAD":
                continue
            scopes = [{"type": "http", "path": p, "method": m} for m, p in ROUTES if m == method]
            if not any(route.matches(scope)[0] == Match.FULL for scope in scopes):
                uncovered.append(f"{method} {route.path}")
    assert checked >= len(ROUTES) - 4, "the walk found the app's routes"
    assert not uncovered, f"routes missing from ROUTES: {uncovered}"


def _http_routes(routes):
    """Every starlette Route, through mounts and included routers (which FastAPI nests)."""
    from starlette.routing import Route

    for route in routes:
        if isinstance(route, Route):
            yield route
        elif hasattr(route, "original_router"):  # an included APIRouter
            yield from _http_routes(route.original_router.routes)
        elif hasattr(route, "routes"):  # a Mount
            yield from _http_routes(route.routes)


def test_generated_token_is_stored_and_reused(tmp_path, capsys):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path / "d")
    create_app(settings, run_reaper=False)
    token = (tmp_path / "d" / "token").read_text().strip()
    first = capsys.readouterr().err
    assert token not in first and str(tmp_path / "d" / "token") in first  # its path, never it
    assert (tmp_path / "d" / "token").stat().st_mode & 0o077 == 0
    with TestClient(create_app(settings, run_reaper=False)) as c:
        assert capsys.readouterr().err.count(token) == 0
        ok = c.get("/api/v1/jobs", headers={"Authorization": f"Bearer {token}"})
        assert ok.status_code == 200


def test_openapi_docs_are_served(client):
    schema = client.get("/openapi.json").json()
    assert "/api/v1/jobs" in schema["paths"]


@pytest.mark.promise(8)
@pytest.mark.sqlite_only  # on PostgreSQL: test_postgres.py's statement-timeout test
def test_locked_database_is_503_with_retry_after(tmp_path):
    import sqlite3

    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path / "d", token=TOKEN, busy_timeout_ms=200)
    with TestClient(create_app(settings, run_reaper=False)) as c:
        holder = sqlite3.connect(tmp_path / "d" / "rolah.db", isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
        try:
            r = c.post(
                JOBS,
                json={"kind": "train", "config": TINY_TRAIN},
                headers={"Authorization": f"Bearer {TOKEN}"},
            )
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert r.status_code == 503 and r.headers["Retry-After"] == "2"
