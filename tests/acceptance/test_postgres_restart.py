"""PostgreSQL restarted under a running job (docs/deploy.md, "A restart of PostgreSQL").

A real `rolah serve` with one worker trains a tiny job on its own PostgreSQL server (started
here, so nothing else sees the restarts): first `pg_ctl restart -m fast` (every session cut,
the server back at once), then a stop of a few seconds and a start. The worker's writes fail
meanwhile and are retried (worker/context.py, retry_while_busy); the API answers 503, never
500. No job, metric row or committed checkpoint is lost; the same worker process finishes the
job in its first attempt, with no lease lost.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers import postgres
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import alive, start_service, stop_service, submit_train, wait_for

pytestmark = pytest.mark.postgresql_only

NO_LIVE = {"ROLAH_LIVE_VIEW": "false"}
LEASE_S = 20.0  # longer than the outage: the worker rides it out, no reap
FLAGS = ["--lease-seconds", str(LEASE_S), "--reaper-interval", "1", "--grace", "15"]
FLAGS += ["--keep-checkpoints", "0"]  # every committed checkpoint stays listed
TRAIN = {**TINY_TRAIN, "iterations": 16, "checkpoint_interval": 1}
DOWN_S = 3.0


def _get(c: httpx.Client, path: str) -> Any:
    """GET path's JSON; None while the database is away (503) or the request fails."""
    try:
        r = c.get(path)
    except httpx.HTTPError:
        return None
    assert r.status_code in (200, 503), (path, r.status_code, r.text)
    return r.json() if r.status_code == 200 else None


def _checkpoints(c: httpx.Client, job_id: int) -> dict[int, str]:
    rows = _get(c, f"/api/v1/jobs/{job_id}/checkpoints") or []
    return {row["iteration"]: row["sha256"] for row in rows}


def _iteration(c: httpx.Client, job_id: int) -> int:
    job = _get(c, f"/api/v1/jobs/{job_id}")
    return int(job["progress"]["iteration"]) if job else 0


@pytest.mark.promise(1, 4, 9)
def test_a_postgresql_restart_mid_run_loses_nothing_and_the_worker_rides_it_out(
    tmp_path: Path, server: postgres.PgServer, figures: Any
) -> None:
    url = postgres.create_database(server.admin_url, "restart")
    service = start_service(
        tmp_path / "data", tmp_path / "serve.log", 1, FLAGS, NO_LIVE, database_url=url
    )
    try:
        with service.client() as c:
            job_id = submit_train(c, TRAIN)["id"]
            (worker,) = service.workers(c)
            wait_for(lambda: len(_checkpoints(c, job_id)) >= 2, 180, "two checkpoints")
            committed = _checkpoints(c, job_id)
            server.restart()  # pg_ctl restart -m fast
            wait_for(lambda: _iteration(c, job_id) >= max(committed) + 2, 120, "progress")
            committed |= _checkpoints(c, job_id)
            server.ctl("stop", "-m", "fast", "-w")
            down_at = time.monotonic()
            during = c.get(f"/api/v1/jobs/{job_id}")
            time.sleep(max(0.0, DOWN_S - (time.monotonic() - down_at)))
            server.ctl("start", "-w", "-t", "60")
            job = wait_for(
                lambda: (j := _get(c, f"/api/v1/jobs/{job_id}")) and j["status"] != "running" and j,
                300,
                "the job to end",
            )
            metrics = c.get(f"/api/v1/jobs/{job_id}/metrics", params={"limit": 1000}).json()
            rows = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()
            events = c.get(f"/api/v1/jobs/{job_id}/events").json()
            after = service.workers(c)
    finally:
        stop_service(service)
    log = service.log()
    assert during.status_code == 503 and during.headers["Retry-After"] == "2", during.text
    assert job["status"] == "succeeded", job
    assert (job["attempt"], job["crash_count"]) == (1, 0)  # no lease lost, nothing reaped
    assert not [e for e in events if "lease expired" in (e["message"] or "")]
    assert [m["iteration"] for m in metrics["items"]] == list(range(1, TRAIN["iterations"] + 1))
    final = {row["iteration"]: row["sha256"] for row in rows}
    assert all(final.get(i) == sha for i, sha in committed.items()), (committed, final)
    assert sorted(final) == list(range(1, TRAIN["iterations"] + 1))
    for row in rows:  # every committed checkpoint's file is there and whole
        name = f"iter-{row['iteration']:04d}-attempt-{row['attempt']}.pt"
        data = (service.data_dir / "jobs" / str(job_id) / "checkpoints" / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == row["sha256"]
    assert [w["id"] for w in after] == [worker["id"]]  # the same worker process throughout
    retries = log.count("database busy or unreachable")
    assert retries >= 1, log[-3000:]  # the worker's writes did meet the outage, and retried
    assert "Traceback" not in log, log[-3000:]
    figures.record("restarts", 2)
    figures.record("down_s", DOWN_S)
    figures.record("worker_retries_logged", retries)
    figures.record("checkpoints_before_the_stop", len(committed))
    assert not alive(int(worker["pid"]))  # stopped with the service, by stop_service
