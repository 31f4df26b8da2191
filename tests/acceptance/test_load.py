"""Concurrency against a real server: a short run of benchmarks/load_test.py (API clients
and queue worker processes at once) and 50 simultaneous idempotent submissions.

The load benchmark itself runs for minutes (docs/promises.md); this keeps the same load
for 20 s so the suite can fail on a single lock error or 5xx.
"""

from __future__ import annotations

import threading

import httpx
import pytest

from benchmarks.load_test import run_load
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import start_service, stop_service


@pytest.mark.slow  # about 15 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(8)
def test_clients_and_workers_together_see_no_lock_error_and_no_5xx(figures, database_url):
    f = run_load(duration=20.0, clients=6, workers=3, database_url=database_url)
    assert f["http_5xx"] == 0, f["http_failures"]
    assert f["database_locked_errors"] == 0, f["worker_errors"]
    assert f["http_status"].get("201", 0) > 0 and f["jobs_finished"] > 0
    ops = f["worker_ops"]
    assert ops["heartbeat"] >= 3 * ops["finish"] and ops["metric"] >= 2 * ops["finish"]
    assert set(f["http"]) == {"submit", "status", "list", "metrics"}
    for name in ("duration_s", "clients", "workers", "jobs_finished", "http_5xx"):
        figures.record(name, f[name])
    figures.record("database_locked_errors", f["database_locked_errors"])
    figures.record("requests", sum(h["n"] for h in f["http"].values()))
    figures.record("submit_p99_ms", round(f["http"]["submit"]["p99_ms"], 1))


@pytest.mark.slow  # about 5-10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(7)
def test_fifty_concurrent_identical_posts_over_http_create_one_job(tmp_path, figures):
    """50 clients POST the same body with the same Idempotency-Key at once to a real server:
    one 201, 49 replays of the same job, one row; the key with another body is 422."""
    service = start_service(tmp_path / "data", tmp_path / "serve.log", workers=0)
    try:
        body = {"kind": "train", "config": {**TINY_TRAIN, "iterations": 3}}
        headers = {"Idempotency-Key": "fifty"}
        barrier = threading.Barrier(50)
        responses: list[httpx.Response] = []

        def post() -> None:
            with service.client() as c:
                barrier.wait()
                responses.append(c.post("/api/v1/jobs", json=body, headers=headers))

        threads = [threading.Thread(target=post) for _ in range(50)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        codes = sorted(r.status_code for r in responses)
        assert codes == [200] * 49 + [201], codes
        assert len({r.json()["id"] for r in responses}) == 1
        with service.client() as c:
            assert c.get("/api/v1/jobs").json()["count"] == 1
            other = c.post("/api/v1/jobs", json={**body, "name": "other"}, headers=headers)
            assert other.status_code == 422 and "Idempotency-Key" in other.text
            assert c.get("/api/v1/jobs").json()["count"] == 1
        figures.record("concurrent_posts", len(responses))
    finally:
        stop_service(service)
