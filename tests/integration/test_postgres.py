"""PostgreSQL itself, on a real server (pytest --backend postgresql; tests/helpers/postgres.py):
the connections' timeouts, claims that skip a locked job, a frozen transaction cut off while
the others proceed (SQLite's frozen-writer case, docs/service.md), a statement cut by
statement_timeout as a 503 and a retry, the reaper never overwriting a worker's write, and
dropped connections replaced. The SQLite counterparts are test_db.py's."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, OperationalError

from server import jobqueue
from server.app import create_app
from server.db import Database, is_transient, upgrade, with_pg_timeouts
from server.models import Job, JobStatus
from server.settings import Settings
from tests.helpers import postgres
from tests.helpers.api import TOKEN
from tests.helpers.configs import TINY_TRAIN
from worker.context import retry_while_busy

pytestmark = pytest.mark.postgresql_only
ROOT = Path(__file__).resolve().parents[2]
LEASE = 30.0


@pytest.fixture
def holder(db: Database) -> Iterator[psycopg.Connection]:
    """A second, plain connection (no timeouts): it takes locks and holds them."""
    conn = psycopg.connect(postgres.conninfo(db.url))
    yield conn
    conn.close()


def _job(db: Database, job_id: int) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
    assert job is not None
    return job


def test_connections_carry_the_timeouts(db, settings):
    with db.read() as s:
        assert s.execute(text("SHOW statement_timeout")).scalar() == "30s"
        assert s.execute(text("SHOW idle_in_transaction_session_timeout")).scalar() == "10s"
    tuned = settings.model_copy(
        update={"pg_statement_timeout_ms": 1500, "pg_idle_in_transaction_timeout_ms": 700}
    )
    other = Database(tuned.resolved_database_url)
    with other.read() as s:
        assert s.execute(text("SHOW statement_timeout")).scalar() == "1500ms"
        assert s.execute(text("SHOW idle_in_transaction_session_timeout")).scalar() == "700ms"
    other.dispose()


@pytest.mark.promise(3)
def test_a_claim_skips_a_locked_job_instead_of_waiting(db, holder):
    first, _ = jobqueue.enqueue(db, "train", {})
    second, _ = jobqueue.enqueue(db, "train", {})
    holder.execute("SELECT id FROM jobs WHERE id = %s FOR UPDATE", (first.id,))
    started = time.monotonic()
    claimed = jobqueue.claim(db, "w", LEASE)
    waited = time.monotonic() - started
    holder.rollback()
    assert claimed is not None and claimed[1].id == second.id  # FOR UPDATE SKIP LOCKED
    assert waited < 2.0
    again = jobqueue.claim(db, "w", LEASE)
    assert again is not None and again[1].id == first.id


FROZEN = """
import os, signal, sys
from sqlalchemy import text
from server.db import Database
db = Database(sys.argv[1])
with db.write() as s:
    s.execute(text("UPDATE jobs SET lease_expires_at = 12345 WHERE id = " + sys.argv[2]))
    print("locked", flush=True)
    os.kill(os.getpid(), signal.SIGSTOP)  # frozen (SIGSTOP, a paused VM) inside the write
print("committed", flush=True)
"""


@pytest.mark.promise(3, 8)
def test_a_frozen_transaction_is_cut_off_and_the_others_proceed(db, database_url, figures):
    """A process frozen while it holds a job row's lock: other jobs are claimed at once (SKIP
    LOCKED), and a write to the frozen row waits only until idle_in_transaction_session_timeout
    ends the frozen session; woken, the frozen process cannot commit."""
    locked, _ = jobqueue.enqueue(db, "train", {})
    other, _ = jobqueue.enqueue(db, "train", {})
    claimed = jobqueue.claim(db, "w1", LEASE)
    assert claimed is not None and claimed[1].id == locked.id
    url = with_pg_timeouts(database_url, 30_000, 1_000)  # the frozen one's idle timeout: 1 s
    cmd = [sys.executable, "-c", FROZEN, url, str(locked.id)]
    child = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert child.stdout is not None and child.stdout.readline() == b"locked\n"
        started = time.monotonic()
        assert jobqueue.claim(db, "w2", LEASE) is not None  # another job: no wait
        claim_s = time.monotonic() - started
        jobqueue.heartbeat(db, claimed[0], LEASE)  # the frozen row: waits for the cut-off
        blocked_s = time.monotonic() - started
    finally:
        child.send_signal(signal.SIGCONT)
        out, err = child.communicate(timeout=60)
    assert claim_s < 0.5 and 0.5 < blocked_s < 10, (claim_s, blocked_s)
    assert child.returncode != 0 and b"committed" not in out
    assert b"idle-in-transaction timeout" in err, err[-500:]
    assert _job(db, locked.id).lease_expires_at != 12345  # its write never landed
    figures.record("frozen_row_blocked_s", round(blocked_s, 2))
    figures.record("other_claim_s", round(claim_s, 3))


@pytest.mark.promise(8)
def test_a_statement_cut_by_the_timeout_is_a_503_and_a_retry_outlasts_it(
    settings, db, holder, figures
):
    """A lock held past statement_timeout: the API answers 503 with Retry-After (never a
    500), and a worker's write retried by retry_while_busy lands once the lock is gone."""
    job, _ = jobqueue.enqueue(db, "train", {})
    tuned = settings.model_copy(update={"pg_statement_timeout_ms": 300})
    short = Database(tuned.resolved_database_url)
    holder.execute("LOCK TABLE jobs IN EXCLUSIVE MODE")
    with TestClient(create_app(tuned, run_reaper=False)) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        r = c.post("/api/v1/jobs", json={"kind": "train", "config": TINY_TRAIN})
    assert r.status_code == 503 and r.headers["Retry-After"] == "2", r.text
    with pytest.raises(OperationalError) as cut:
        jobqueue.request_cancel(short, job.id)
    assert is_transient(cut.value) and getattr(cut.value.orig, "sqlstate", "") == "57014"
    release = threading.Timer(1.5, holder.rollback)
    release.start()
    started = time.monotonic()
    cancelled = retry_while_busy(jobqueue.request_cancel, short, job.id)
    figures.record("retried_for_s", round(time.monotonic() - started, 2))
    release.join()
    assert cancelled.status == JobStatus.cancelled
    short.dispose()


HOLD_S = 5.0
"""How long the test below holds a row's lock."""


@pytest.mark.promise(3)
def test_the_reaper_skips_a_row_being_written_and_never_overwrites_it(db, holder):
    """A heartbeat in flight on an expired lease (its row locked): the reaper neither waits
    for it nor re-queues the job after it committed."""
    job, _ = jobqueue.enqueue(db, "train", {})
    claimed = jobqueue.claim(db, "w", 10.0, now=1000.0)
    assert claimed is not None
    lease = claimed[0]
    holder.execute("UPDATE jobs SET lease_expires_at = 1e12 WHERE id = %s", (job.id,))
    # the lock is held 5 s: a reaper that waited for it takes 5 s, one that skips it far
    # less even on a loaded machine (a 1 s hold once read 0.94 s under load: ambiguous)
    started = time.monotonic()
    commit = threading.Timer(HOLD_S, holder.commit)
    commit.start()
    reaped = jobqueue.reap(db, now=2000.0)
    waited = time.monotonic() - started
    commit.join()
    assert reaped == [] and waited < HOLD_S - 1.5, (reaped, waited)
    assert jobqueue.reap(db, now=2000.0) == []  # committed: the lease is no longer expired
    row = _job(db, job.id)
    assert row.status == JobStatus.running and row.lease_token == lease.token


def test_dropped_connections_are_replaced_and_errors_are_classified(db, holder):
    """Sessions ended by the server (pg_terminate_backend, as a restart does): the pool's
    pre-ping replaces them. A refused connection is transient; a constraint violation is not."""
    job, _ = jobqueue.enqueue(db, "train", {})
    with db.read() as s:
        mine = s.execute(text("SELECT pg_backend_pid()")).scalar()
    holder.execute("SELECT pg_terminate_backend(%s)", (mine,))
    holder.commit()
    assert _job(db, job.id).status == JobStatus.queued  # a new connection, no error
    refused = Database(f"postgresql+psycopg://rolah@127.0.0.1:{postgres.free_port()}/x")
    with pytest.raises(DBAPIError) as down, refused.read() as s:
        s.execute(text("SELECT 1"))
    assert is_transient(down.value)
    refused.dispose()
    with pytest.raises(DBAPIError) as dup, db.write() as s:
        s.execute(text("INSERT INTO jobs SELECT * FROM jobs WHERE id = :i"), {"i": job.id})
    assert not is_transient(dup.value)


def test_a_fresh_database_upgrades_and_serves(database_url):
    """The default data dir stays SQLite; ROLAH_DATABASE_URL moves the service to PostgreSQL."""
    assert database_url is not None
    db = Database(Settings(database_url=database_url).resolved_database_url)
    upgrade(db)
    assert db.engine.dialect.name == "postgresql" and not db.is_sqlite
    db.dispose()
