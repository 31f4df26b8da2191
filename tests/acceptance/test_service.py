"""The real service: `rolah serve` with 2 worker processes, driven over HTTP and curl.

Submit -> succeed -> download with the documented curl command -> load; kill -9 a
worker mid-job -> re-queued after its lease, resumed from its last checkpoint;
cancel queued and running jobs; SIGTERM stops every process.
docs/promises.md, promises 2, 5, 6, 9, 12, 13.
"""

from __future__ import annotations

import hashlib
import os
import re
import signal
import socket
import sqlite3
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers.api import TINY_TRAIN
from tests.helpers.service import Service, alive, get_job, submit_train, wait_for
from worker.rl.checkpoint import load_checkpoint

DOCS = Path(__file__).resolve().parents[2] / "docs" / "service.md"
LEASE_S, REAPER_S = 3.0, 1.0
KILLED_ITERATIONS, FENCED_ITERATIONS = 30, 40
"""Long enough that the job is still running when the test kills or stops its worker: a tiny
iteration takes about 0.15 s, and an 8-iteration job once finished before the SIGSTOP in CI."""


def _submit(c: httpx.Client, **overrides: Any) -> dict[str, Any]:
    return submit_train(c, {**TINY_TRAIN, **overrides})


def _wait_status(c: httpx.Client, job_id: int, status: str, timeout: float) -> dict[str, Any]:
    def reached() -> dict[str, Any] | None:
        job = get_job(c, job_id)
        assert job["status"] not in {"failed", "cancelled", "succeeded"} - {status}, job
        return job if job["status"] == status else None

    result: dict[str, Any] = wait_for(reached, timeout, f"job {job_id} to be {status}")
    return result


def _wait_metric(c: httpx.Client, job_id: int) -> None:
    def has_metric() -> bool:
        return bool(c.get(f"/api/v1/jobs/{job_id}/metrics").json()["items"])

    wait_for(has_metric, 120, f"a metric of job {job_id}")


def _documented_curl() -> str:
    """The download command docs/service.md gives, exactly."""
    lines = [ln.strip() for ln in DOCS.read_text().splitlines()]
    (line,) = [ln for ln in lines if ln.startswith("curl ") and "checkpoints/latest" in ln]
    return line


@pytest.mark.promise(11, 13)
def test_train_job_succeeds_and_the_documented_curl_downloads_a_loadable_checkpoint(
    service: Service, tmp_path: Path
) -> None:
    with service.client() as c:
        job = _submit(c)
        done = _wait_status(c, job["id"], "succeeded", 180)
        assert done["progress"]["iteration"] == 4 and done["attempt"] == 1
        listed = c.get(f"/api/v1/jobs/{job['id']}/checkpoints").json()
    assert listed[-1]["iteration"] == 4
    command = _documented_curl()
    command = command.replace("127.0.0.1:8000", f"127.0.0.1:{service.port}")
    command = re.sub(r"/jobs/\d+/", f"/jobs/{job['id']}/", command)
    env = {**os.environ, "TOKEN": service.token}
    subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, check=True, timeout=60)
    saved = tmp_path / f"job-{job['id']}-iter-0004.pt"
    assert saved.exists(), list(tmp_path.iterdir())
    assert hashlib.sha256(saved.read_bytes()).hexdigest() == listed[-1]["sha256"]
    assert load_checkpoint(saved)["iteration"] == 4


@pytest.mark.slow  # about 20 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 2, 4, 10)
def test_a_killed_workers_job_is_requeued_and_resumes_from_its_checkpoint(
    service: Service,
) -> None:
    with service.client() as c:
        job = _submit(c, iterations=KILLED_ITERATIONS, checkpoint_interval=2)
        job_id = job["id"]

        def has_checkpoint() -> bool:
            rows = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()
            return bool(rows) and get_job(c, job_id)["status"] == "running"

        wait_for(has_checkpoint, 120, "a first checkpoint")
        time.sleep(0.4)  # land the kill at some moment inside a later iteration
        running = get_job(c, job_id)
        (victim,) = [w for w in service.workers(c) if w["id"] == running["worker_id"]]
        os.kill(victim["pid"], signal.SIGKILL)
        _assert_still_running(c, job_id, KILLED_ITERATIONS)
        killed_at = time.monotonic()
        last_ckpt = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()[-1]["iteration"]

        requeued = wait_for(
            lambda: get_job(c, job_id)["attempt"] == 2, LEASE_S + REAPER_S + 20, "the re-claim"
        )
        assert requeued
        assert time.monotonic() - killed_at <= LEASE_S + REAPER_S + 20
        done = _wait_status(c, job_id, "succeeded", 240)
        metrics = c.get(f"/api/v1/jobs/{job_id}/metrics").json()["items"]
        events = c.get(f"/api/v1/jobs/{job_id}/events").json()
        checkpoints = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()

        def restarted() -> bool:  # rolah serve replaced the killed worker
            pids = {w["pid"] for w in service.workers(c) if w["alive"]}
            return len(pids) == 2 and victim["pid"] not in pids

        wait_for(restarted, 60, "a replacement worker")
    assert done["attempt"] == 2 and done["crash_count"] == 1
    assert done["worker_id"] != victim["id"]
    assert done["result"]["resumed_from"] >= last_ckpt >= 2
    assert [m["iteration"] for m in metrics] == list(range(1, KILLED_ITERATIONS + 1))  # one each
    assert any("lease expired" in (e["message"] or "") for e in events)
    for row in checkpoints:  # every committed checkpoint is complete and loads
        path = service.data_dir / "jobs" / str(job_id) / "checkpoints"
        (file,) = path.glob(f"iter-{row['iteration']:04d}-attempt-{row['attempt']}.pt")
        assert hashlib.sha256(file.read_bytes()).hexdigest() == row["sha256"]
        assert load_checkpoint(file)["iteration"] == row["iteration"]


def _assert_still_running(c: httpx.Client, job_id: int, iterations: int) -> None:
    """The job had iterations left when its worker was killed or stopped (else the test would
    wait for a takeover that cannot come)."""
    job = get_job(c, job_id)
    assert job["status"] == "running" and job["progress"]["iteration"] < iterations, job


def _stop_outside_a_write(pid: int, service: Service, tries: int = 20) -> None:
    """SIGSTOP `pid` at a moment it holds no SQLite write lock.

    A process stopped inside a write transaction keeps SQLite's one write lock, so no
    other process can write (reap, claim) until it runs again: 1 to 2 stops in 100 at
    a random moment land there (benchmarks/frozen_writer.py). SQLite cannot break a
    live process's lock; that case is the busy database's 503 (promise 8), not
    fencing, so this test avoids it. PostgreSQL ends a session frozen inside a
    transaction (idle_in_transaction_session_timeout, tests/integration/test_postgres.py):
    any moment does there.
    """
    if service.database_url is not None:
        os.kill(pid, signal.SIGSTOP)
        return
    db_path = service.data_dir / "rolah.db"
    probe = sqlite3.connect(db_path, timeout=1.0, isolation_level=None)
    try:
        for _ in range(tries):
            os.kill(pid, signal.SIGSTOP)
            try:
                probe.execute("BEGIN IMMEDIATE")
                probe.execute("ROLLBACK")
                return
            except sqlite3.OperationalError:  # stopped mid-write: let it finish, stop again
                os.kill(pid, signal.SIGCONT)
                time.sleep(0.05)
    finally:
        probe.close()
    raise AssertionError(f"worker {pid} held the write lock at each of {tries} stops")


@pytest.mark.slow  # about 20 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(3)
def test_a_worker_stopped_past_its_lease_is_fenced_out(service: Service) -> None:
    """SIGSTOP a worker past its lease, another claims the job, SIGCONT: its writes are refused."""
    with service.client() as c:
        job_id = _submit(c, iterations=FENCED_ITERATIONS, checkpoint_interval=2)["id"]
        wait_for(lambda: c.get(f"/api/v1/jobs/{job_id}/metrics").json()["items"], 120, "a metric")
        running = get_job(c, job_id)
        (victim,) = [w for w in service.workers(c) if w["id"] == running["worker_id"]]
        _stop_outside_a_write(victim["pid"], service)
        try:
            _assert_still_running(c, job_id, FENCED_ITERATIONS)
            wait_for(lambda: get_job(c, job_id)["attempt"] == 2, 30, "another worker's claim")
        finally:
            os.kill(victim["pid"], signal.SIGCONT)
        done = _wait_status(c, job_id, "succeeded", 240)
        metrics = c.get(f"/api/v1/jobs/{job_id}/metrics").json()["items"]
        events = c.get(f"/api/v1/jobs/{job_id}/events").json()
        assert alive(victim["pid"])  # it stopped the job, not itself
        idle = wait_for(
            lambda: [w for w in service.workers(c) if w["id"] == victim["id"]][0]["job_id"] is None,
            30,
            "the fenced-out worker to drop the job",
        )
        assert idle
    (takeover,) = [e for e in events if e["to_status"] == "running" and e["attempt"] == 2]
    assert done["attempt"] == 2 and done["worker_id"] != victim["id"]
    assert [m["iteration"] for m in metrics] == list(range(1, FENCED_ITERATIONS + 1))
    assert all(m["created_at"] < takeover["at"] for m in metrics if m["attempt"] == 1)
    assert not [
        e for e in events if e["attempt"] == 1 and e["to_status"] in ("succeeded", "failed")
    ]


@pytest.mark.slow  # about 5-10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(6)
def test_cancel_queued_at_once_and_running_within_an_iteration(service: Service) -> None:
    with service.client() as c:
        long_jobs = [_submit(c, iterations=1000, checkpoint_interval=500) for _ in range(2)]
        for j in long_jobs:
            _wait_metric(c, j["id"])
        queued = _submit(c)
        r = c.post(f"/api/v1/jobs/{queued['id']}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        started = time.monotonic()
        for j in long_jobs:
            assert c.post(f"/api/v1/jobs/{j['id']}/cancel").status_code == 200
        for j in long_jobs:
            final = _wait_status(c, j["id"], "cancelled", 30)
            assert final["attempt"] == 1
        assert time.monotonic() - started < 30
        assert get_job(c, queued["id"])["attempt"] == 0  # never claimed
        time.sleep(LEASE_S + REAPER_S + 1)
        assert all(get_job(c, j["id"])["status"] == "cancelled" for j in long_jobs)  # not retried


@pytest.mark.promise(14)
def test_bad_requests_over_http_are_4xx_and_lose_nothing(service: Service) -> None:
    with service.client() as c:
        before = c.get("/api/v1/jobs").json()["count"]
        cases = [
            c.post("/api/v1/jobs", json={"kind": "train", "config": {"iterations": 10**12}}),
            c.post(
                "/api/v1/jobs", content=b"{" * 100_000, headers={"Content-Type": "application/json"}
            ),
            c.post("/api/v1/jobs", content=b"x" * 2_000_000),
            c.get("/api/v1/jobs/1/checkpoints/..%2F..%2Fetc%2Fpasswd"),
            c.get("/api/v1/jobs/1/checkpoints/%00"),
            httpx.get(f"{service.base}/api/v1/jobs"),
        ]
        assert [r.status_code // 100 for r in cases] == [4] * len(cases), [
            (r.status_code, r.text[:200]) for r in cases
        ]
        assert _raw_status(service.port, "Authorization: Bearer ") == 401
        assert _raw_status(service.port, "Authorization: Bearer wrong") == 401
        assert c.get("/api/v1/jobs").json()["count"] == before


def _raw_status(port: int, header: str) -> int:
    """A request as bytes on a socket (httpx refuses a header such as 'Bearer ')."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(f"GET /api/v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n{header}\r\n\r\n".encode())
        return int(sock.recv(4096).split()[1])


@pytest.mark.promise(12)
def test_token_generated_stored_and_never_printed(service: Service) -> None:
    log = service.log()
    assert log.count(service.token) == 0
    assert str(service.data_dir / "token") in log
    assert (service.data_dir / "token").stat().st_mode & 0o077 == 0


@pytest.mark.slow  # about 5-10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1)
def test_sigterm_stops_the_api_and_every_worker_and_gives_jobs_back(service: Service) -> None:
    with service.client() as c:
        job = _submit(c, iterations=1000, checkpoint_interval=500)
        wait_for(
            lambda: c.get(f"/api/v1/jobs/{job['id']}/metrics").json()["items"], 120, "a metric"
        )
        pids = {w["pid"] for w in service.workers(c) if w["alive"]}
    service.proc.send_signal(signal.SIGTERM)
    assert service.proc.wait(timeout=30) == 0
    assert not [p for p in pids if alive(p)]
    from server.db import Database
    from server.models import Job

    db = Database(service.url)
    with db.read() as s:
        row = s.get(Job, job["id"])
        assert row is not None and (row.status, row.crash_count) == ("queued", 0)
    db.dispose()
