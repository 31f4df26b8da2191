"""The queue functions on a real SQLite file, with a fake clock.

docs/promises.md, promises 2, 3, 4, 5, 6, 7.
"""

from __future__ import annotations

import random
import threading
import time

import pytest
from sqlalchemy import func, select

from server import jobqueue
from server.db import Database
from server.models import Job, JobEvent, JobStatus, Metric, Worker, WorkerState

T0 = 1_000_000.0
LEASE = 10.0


def _enqueue(db, n=1, **kw):
    return [jobqueue.enqueue(db, "train", {"i": i}, now=T0, **kw)[0].id for i in range(n)]


def _claim(db: Database, worker_id: str, **kw: float) -> tuple[jobqueue.Lease, Job]:
    claimed = jobqueue.claim(db, worker_id, LEASE, **kw)
    assert claimed is not None, "nothing to claim"
    return claimed


def _job(db, job_id) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
    assert job is not None
    return job


def test_claim_takes_the_oldest_and_sets_the_lease(db):
    first, _second = _enqueue(db, 2)
    lease, job = _claim(db, "w1", now=T0 + 1)
    assert (lease.job_id, lease.attempt, job.status) == (first, 1, "running")
    assert job.lease_expires_at == T0 + 1 + LEASE and job.worker_id == "w1"


def test_claim_on_an_empty_queue_returns_none(db):
    assert jobqueue.claim(db, "w1", LEASE) is None


@pytest.mark.promise(3, 8)
def test_concurrent_claims_never_share_a_job(db):
    _enqueue(db, 30)
    got: list[int] = []
    lock = threading.Lock()

    def claimer(name: str) -> None:
        while (c := jobqueue.claim(db, name, LEASE)) is not None:
            with lock:
                got.append(c[0].job_id)

    threads = [threading.Thread(target=claimer, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == list(range(1, 31))


def test_heartbeat_extends_the_lease_and_reports_cancel(db):
    (job_id,) = _enqueue(db)
    lease, _ = _claim(db, "w1", now=T0)
    assert jobqueue.heartbeat(db, lease, LEASE, now=T0 + 5) is False
    assert _job(db, job_id).lease_expires_at == T0 + 5 + LEASE
    assert jobqueue.reap(db, now=T0 + 12) == []  # renewed: not expired
    jobqueue.request_cancel(db, job_id, now=T0 + 6)
    assert jobqueue.heartbeat(db, lease, LEASE, now=T0 + 7) is True


@pytest.mark.promise(2)
def test_expired_lease_is_requeued_then_reclaimed_with_attempt_plus_one(db):
    (job_id,) = _enqueue(db)
    jobqueue.claim(db, "w1", LEASE, now=T0)
    reaped = jobqueue.reap(db, now=T0 + LEASE + 0.1)
    assert reaped == [jobqueue.Reaped(job_id, 1, JobStatus.queued)]
    lease, job = _claim(db, "w2", now=T0 + 12)
    assert (lease.attempt, job.crash_count, job.worker_id) == (2, 1, "w2")


@pytest.mark.promise(5)
def test_retries_are_capped_and_the_job_fails_with_the_reason(db):
    (job_id,) = _enqueue(db, max_retries=2)
    t = T0
    for _ in range(3):
        assert jobqueue.claim(db, "w", LEASE, now=t) is not None
        t += LEASE + 1
        jobqueue.reap(db, now=t)
    job = _job(db, job_id)
    assert job.status == "failed" and job.crash_count == 3
    assert "retry limit 2" in (job.error or "")
    assert jobqueue.claim(db, "w", LEASE, now=t) is None


@pytest.mark.promise(3)
def test_fenced_out_worker_cannot_write(db, settings):
    (job_id,) = _enqueue(db)
    old, _ = _claim(db, "w1", now=T0)
    jobqueue.reap(db, now=T0 + LEASE + 1)
    new, _ = _claim(db, "w2", now=T0 + LEASE + 2)
    for write in (
        lambda: jobqueue.heartbeat(db, old, LEASE),
        lambda: jobqueue.record_metric(db, old, 1, {"x": 1}),
        lambda: jobqueue.record_checkpoint(db, old, 1, "jobs/1/x.pt", 1, "0" * 64),
        lambda: jobqueue.record_artifact(db, old, "a", "jobs/1/a", 1, "0" * 64, "text/plain"),
        lambda: jobqueue.finish(db, old, JobStatus.succeeded),
        lambda: jobqueue.release(db, old, "bye"),
    ):
        with pytest.raises(jobqueue.LeaseLost):
            write()
    assert jobqueue.heartbeat(db, new, LEASE) is False
    assert _job(db, job_id).status == "running"


@pytest.mark.promise(1, 4)
def test_metrics_are_one_row_per_iteration_across_attempts(db):
    (job_id,) = _enqueue(db)
    a1, _ = _claim(db, "w1", now=T0)
    assert jobqueue.record_metric(db, a1, 1, {"r": 1.0}, now=T0)
    assert jobqueue.record_metric(db, a1, 2, {"r": 2.0}, now=T0)
    jobqueue.reap(db, now=T0 + LEASE + 1)
    a2, _ = _claim(db, "w2", now=T0 + LEASE + 2)
    assert not jobqueue.record_metric(db, a2, 2, {"r": 2.5})  # replayed iteration: ignored
    assert jobqueue.record_metric(db, a2, 3, {"r": 3.0})
    with db.read() as s:
        rows = s.execute(select(Metric.iteration, Metric.attempt).order_by(Metric.iteration)).all()
    assert [tuple(r) for r in rows] == [(1, 1), (2, 1), (3, 2)]
    assert _job(db, job_id).iteration == 3


@pytest.mark.promise(6)
def test_cancel_queued_is_immediate_and_never_claimed(db):
    (job_id,) = _enqueue(db)
    job = jobqueue.request_cancel(db, job_id)
    assert job.status == "cancelled" and job.finished_at is not None
    assert jobqueue.claim(db, "w", LEASE) is None


@pytest.mark.promise(6)
def test_cancel_running_sets_the_flag_and_a_lost_worker_is_never_retried(db):
    (job_id,) = _enqueue(db)
    jobqueue.claim(db, "w1", LEASE, now=T0)
    assert jobqueue.request_cancel(db, job_id, now=T0 + 1).cancel_requested
    assert jobqueue.reap(db, now=T0 + LEASE + 1)[0].new_status == JobStatus.cancelled
    assert jobqueue.claim(db, "w2", LEASE) is None


def _claim_on_cue(url: str, barrier: threading.Barrier, out: list[object]) -> None:
    other = Database(url)
    barrier.wait()
    out.append(jobqueue.claim(other, "racer", LEASE))
    other.dispose()


@pytest.mark.promise(6)
def test_cancel_racing_a_claim_is_never_lost(db, tmp_path, figures):
    """Cancel and claim at the same moment, from two connections, many times: either the
    cancel wins (job cancelled, never claimed) or the claim does (running, the flag set and
    seen by the worker's next heartbeat); never a claimed job marked cancelled, never a
    running job that missed its cancel."""
    url = str(db.engine.url)
    jitter = random.Random(6)
    outcomes = {"cancel first": 0, "claim first": 0}
    for i in range(30):
        (job_id,) = _enqueue(db)
        barrier = threading.Barrier(2)
        claimed: list[object] = []
        thread = threading.Thread(target=_claim_on_cue, args=(url, barrier, claimed))
        thread.start()
        barrier.wait()
        time.sleep(0.0 if i % 2 else jitter.uniform(0.0, 0.03))  # so both sides win at times
        jobqueue.request_cancel(db, job_id)
        thread.join()
        with db.read() as s:
            job = s.get(Job, job_id)
        assert job is not None and job.cancel_requested
        if claimed[0] is None:
            assert job.status == JobStatus.cancelled
            outcomes["cancel first"] += 1
        else:
            lease = claimed[0][0]  # type: ignore[index]
            assert job.status == JobStatus.running
            assert jobqueue.heartbeat(db, lease, LEASE) is True  # the worker sees the cancel
            jobqueue.finish(db, lease, JobStatus.cancelled, error="cancelled by request")
            outcomes["claim first"] += 1
    assert min(outcomes.values()) > 0, outcomes  # the race went both ways
    figures.record("races", 30)
    for name, n in outcomes.items():
        figures.record(name, n)


def test_cancel_finished_or_missing_raises(db):
    (job_id,) = _enqueue(db)
    lease, _ = _claim(db, "w1")
    jobqueue.finish(db, lease, JobStatus.succeeded)
    with pytest.raises(jobqueue.JobFinished):
        jobqueue.request_cancel(db, job_id)
    with pytest.raises(jobqueue.JobNotFound):
        jobqueue.request_cancel(db, 999)


@pytest.mark.promise(5)
def test_release_requeues_without_counting_a_crash(db):
    (job_id,) = _enqueue(db)
    lease, _ = _claim(db, "w1")
    jobqueue.release(db, lease, "stopping")
    job = _job(db, job_id)
    assert (job.status, job.crash_count, job.lease_token) == ("queued", 0, None)


def test_every_transition_is_an_event(db):
    (job_id,) = _enqueue(db)
    lease, _ = _claim(db, "w1")
    jobqueue.finish(db, lease, JobStatus.failed, error="boom")
    with db.read() as s:
        events = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id))
        steps = [(e.from_status, e.to_status) for e in events]
    assert steps == [(None, "queued"), ("queued", "running"), ("running", "failed")]


@pytest.mark.promise(14)
def test_queue_cap(db):
    _enqueue(db, 3, max_queued=3)
    with pytest.raises(jobqueue.QueueFull):
        jobqueue.enqueue(db, "train", {}, max_queued=3)


@pytest.mark.promise(7)
def test_fifty_concurrent_identical_submissions_create_one_job(db):
    results: list[int] = []
    barrier = threading.Barrier(50)

    def submit() -> None:
        barrier.wait()
        job, _ = jobqueue.enqueue(db, "train", {"a": 1}, idempotency_key="k1", request_hash="h")
        results.append(job.id)

    threads = [threading.Thread(target=submit) for _ in range(50)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 1
    assert len(set(results)) == 1 and len(results) == 50
    with pytest.raises(jobqueue.IdempotencyConflict):
        jobqueue.enqueue(db, "train", {"a": 2}, idempotency_key="k1", request_hash="other")


def _worker(db: Database, worker_id: str) -> Worker:
    with db.read() as s:
        row = s.get(Worker, worker_id)
    assert row is not None
    return row


def test_a_worker_is_lost_exactly_when_it_is_no_longer_alive(db):
    """One definition: alive while seen within a lease; the reaper marks the others lost."""
    jobqueue.worker_seen(
        db, "w1", hostname="h", pid=1, state=WorkerState.busy, job_id=None, now=0.0
    )
    jobqueue.worker_seen(
        db, "w2", hostname="h", pid=2, state=WorkerState.stopped, job_id=None, now=0
    )
    jobqueue.reap(db, now=LEASE, lease_s=LEASE)
    w1 = _worker(db, "w1")
    assert w1.state == WorkerState.busy and jobqueue.worker_alive(w1, LEASE, LEASE)
    jobqueue.reap(db, now=LEASE + 0.5, lease_s=LEASE)
    w1 = _worker(db, "w1")
    assert w1.state == WorkerState.lost and not jobqueue.worker_alive(w1, LEASE + 0.5, LEASE)
    assert _worker(db, "w2").state == WorkerState.stopped  # a clean exit is never "lost"
    jobqueue.worker_seen(db, "w1", hostname="h", pid=1, state="idle", job_id=None, now=LEASE + 1)
    w1 = _worker(db, "w1")
    assert w1.state == WorkerState.idle and jobqueue.worker_alive(w1, LEASE + 1, LEASE)
    with pytest.raises(ValueError):
        jobqueue.worker_seen(db, "w1", hostname="h", pid=1, state="asleep", job_id=None)
