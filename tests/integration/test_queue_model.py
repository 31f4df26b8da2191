"""A hypothesis state machine over the queue: submit, claim, heartbeat, expire, reap, cancel,
record, finish, with a fake clock; the invariants hold after every step: at most one live
lease per job, no job lost, no job both cancelled and retried, terminal states final, capped
retries, one metric row per step (docs/promises.md, promises 1-6)."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)
from sqlalchemy import func, select

from server import jobqueue
from server.db import Database, upgrade
from server.models import TERMINAL, Job, JobStatus, Metric
from tests.helpers import postgres

LEASE = 10.0
MAX_RETRIES = 2


class QueueMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.tmp = tempfile.TemporaryDirectory()
        self.url = postgres.fresh_database("queue_model")  # under --backend postgresql
        self.db = Database(self.url or f"sqlite:///{Path(self.tmp.name) / 'q.db'}")
        upgrade(self.db)
        self.now = 1_000.0
        self.leases: list[jobqueue.Lease] = []  # every lease ever handed out
        self.finished: set[int] = set()  # jobs we saw reach a terminal state
        self.submitted = 0
        self.cancel_attempt: dict[int, int] = {}  # job -> its attempt when a cancel was seen

    def teardown(self) -> None:
        self.db.dispose()
        self.tmp.cleanup()
        if self.url is not None:
            postgres.drop_database(self.url)

    def _jobs(self) -> list[Job]:
        with self.db.read() as s:
            return list(s.scalars(select(Job)))

    @rule()
    def submit(self) -> None:
        jobqueue.enqueue(self.db, "train", {}, max_retries=MAX_RETRIES, now=self.now)
        self.submitted += 1

    @rule()
    def claim(self) -> None:
        claimed = jobqueue.claim(self.db, "w", LEASE, now=self.now)
        if claimed is not None:
            self.leases.append(claimed[0])

    @rule(dt=st.floats(min_value=0.1, max_value=2 * LEASE))
    def advance(self, dt: float) -> None:
        self.now += dt

    @rule()
    def reap(self) -> None:
        jobqueue.reap(self.db, now=self.now)

    @precondition(lambda self: self.leases)
    @rule(i=st.integers(min_value=0), step=st.integers(min_value=1, max_value=5))
    def worker_writes(self, i: int, step: int) -> None:
        """Any lease, current or stale, tries to write; only the current one may succeed."""
        lease = self.leases[i % len(self.leases)]
        current = self._holds(lease)
        try:
            jobqueue.heartbeat(self.db, lease, LEASE, now=self.now)
            jobqueue.record_metric(self.db, lease, step, {"s": step}, now=self.now)
            assert current, f"stale lease {lease} wrote"
        except jobqueue.LeaseLost:
            assert not current, f"current lease {lease} was refused"

    @precondition(lambda self: self.leases)
    @rule(i=st.integers(min_value=0), ok=st.booleans())
    def finish(self, i: int, ok: bool) -> None:
        lease = self.leases[i % len(self.leases)]
        status = JobStatus.succeeded if ok else JobStatus.failed
        try:
            jobqueue.finish(self.db, lease, status, now=self.now)
        except jobqueue.LeaseLost:
            assert not self._holds(lease)

    @rule(job=st.integers(min_value=1, max_value=8))
    def cancel(self, job: int) -> None:
        with contextlib.suppress(jobqueue.JobNotFound, jobqueue.JobFinished):
            jobqueue.request_cancel(self.db, job, now=self.now)

    def _holds(self, lease: jobqueue.Lease) -> bool:
        with self.db.read() as s:
            job = s.get(Job, lease.job_id)
        return bool(
            job is not None
            and job.status == JobStatus.running
            and job.attempt == lease.attempt
            and job.lease_token == lease.token
        )

    @invariant()
    def terminal_states_are_final(self) -> None:
        jobs = {j.id: j for j in self._jobs()}
        for job_id in self.finished:
            assert jobs[job_id].status in TERMINAL
        self.finished |= {j.id for j in jobs.values() if j.status in TERMINAL}

    @invariant()
    def leases_and_retries_are_consistent(self) -> None:
        for job in self._jobs():
            running = job.status == JobStatus.running
            assert (job.lease_token is not None) == running
            assert job.crash_count <= MAX_RETRIES + 1
            if job.crash_count > MAX_RETRIES:
                assert job.status in (JobStatus.failed, JobStatus.cancelled)
            if job.status == JobStatus.cancelled:
                assert job.cancel_requested

    @invariant()
    def no_job_is_lost(self) -> None:
        jobs = self._jobs()
        assert len(jobs) == self.submitted
        assert all(j.status in (JobStatus.queued, JobStatus.running, *TERMINAL) for j in jobs)

    @invariant()
    def at_most_one_live_lease_per_job(self) -> None:
        for job in self._jobs():
            holders = [lease for lease in self.leases if lease.job_id == job.id]
            assert sum(self._holds(lease) for lease in holders) <= 1

    @invariant()
    def a_cancelled_job_is_never_retried(self) -> None:
        """After a cancel request a job is never queued again nor given a new attempt."""
        for job in self._jobs():
            if not job.cancel_requested:
                continue
            first = self.cancel_attempt.setdefault(job.id, job.attempt)
            assert job.status != JobStatus.queued
            assert job.attempt == first, f"job {job.id} retried after its cancel"

    @invariant()
    def one_metric_row_per_step(self) -> None:
        with self.db.read() as s:
            rows = s.execute(
                select(Metric.job_id, Metric.iteration, func.count()).group_by(
                    Metric.job_id, Metric.iteration
                )
            ).all()
        assert all(count == 1 for _, _, count in rows)


@pytest.mark.slow  # about 5-10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 2, 3, 4, 5, 6)
def test_queue_state_machine() -> None:
    settings = hsettings(max_examples=25, stateful_step_count=30, deadline=None)
    run_state_machine_as_test(QueueMachine, settings=settings)
