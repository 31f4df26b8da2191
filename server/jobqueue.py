"""The job queue as plain functions over the database (procrastinate's shape).

A job may need others (`job_dependencies`, a study's steps): it is claimed only after all
of them succeeded, and is cancelled while queued when one of them fails or is cancelled.

enqueue, claim, heartbeat, finish, release, request_cancel, reap, and the
fenced effects record_metric / record_checkpoint / record_artifact /
set_live_port. Every
write a worker makes is conditional on its `Lease` (job id, attempt, lease
token) and the job still running: a worker whose lease was taken over gets
`LeaseLost` and must stop. This module imports no FastAPI, so a worker never
loads the web stack.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import (
    ColumnElement,
    CursorResult,
    Table,
    bindparam,
    delete,
    func,
    insert,
    select,
    text,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db import Database
from server.models import (
    TERMINAL,
    Artifact,
    Checkpoint,
    Job,
    JobDependency,
    JobEvent,
    JobStatus,
    Metric,
    Worker,
    WorkerState,
)
from server.settings import Settings

DEFAULT_LEASE_S: float = Settings.model_fields["lease_s"].default


class QueueError(Exception):
    """Base of the queue's errors."""


class LeaseLost(QueueError):
    """The job is no longer this worker's (lease expired and reaped, cancelled, finished)."""


class QueueFull(QueueError):
    """Too many queued jobs."""


class IdempotencyConflict(QueueError):
    """An Idempotency-Key reused with another request body."""


class JobNotFound(QueueError):
    pass


class JobFinished(QueueError):
    """The job is already in a terminal state."""


@dataclass(frozen=True)
class Lease:
    """A worker's claim on one attempt of a job; every worker write carries it."""

    job_id: int
    attempt: int
    token: str


def _now(s: Session, now: float | None) -> float:
    """`now` (a test's clock), else the database's clock: every host's leases, heartbeats and
    reaper read the one clock, so a worker whose own clock is off loses and duplicates
    nothing (docs/deploy.md)."""
    return database_time(s) if now is None else now


def database_time(s: Session) -> float:
    """Unix seconds by the database server's clock (SQLite: this host's, it is embedded)."""
    dialect = s.get_bind().dialect.name
    if dialect == "postgresql":
        sql = "SELECT EXTRACT(EPOCH FROM clock_timestamp())"
    elif dialect == "sqlite":
        sql = "SELECT (julianday('now') - 2440587.5) * 86400.0"
    else:
        return time.time()
    return float(s.execute(text(sql)).scalar_one())


def db_now(db: Database) -> float:
    """The database's clock, read in its own transaction (the API's view of liveness)."""
    with db.read() as s:
        return database_time(s)


JOBS = cast(Table, Job.__table__)  # Core: the ORM costs most of a claim otherwise
EVENTS = cast(Table, JobEvent.__table__)
DEPS = cast(Table, JobDependency.__table__)
NEEDED = JOBS.alias("needed")


def add_event(
    s: Session, job_id: int, old: str | None, new: str, attempt: int, at: float, msg: str | None
) -> None:
    values = {
        "job_id": job_id,
        "from_status": old,
        "to_status": new,
        "attempt": attempt,
        "at": at,
        "message": msg,
    }
    s.execute(insert(EVENTS), values)


_FENCE: tuple[ColumnElement[bool], ...] = (
    JOBS.c.id == bindparam("f_id"),
    JOBS.c.attempt == bindparam("f_attempt"),
    JOBS.c.lease_token == bindparam("f_token"),
    JOBS.c.status == JobStatus.running.value,
)


def _touch(s: Session, lease: Lease, now: float, **values: Any) -> bool:
    """Fenced update of the job row; returns its cancel flag or raises LeaseLost."""
    stmt = update(JOBS).where(*_FENCE).values(updated_at=now, **values)
    params = {"f_id": lease.job_id, "f_attempt": lease.attempt, "f_token": lease.token}
    row = s.execute(stmt.returning(JOBS.c.cancel_requested), params).first()
    if row is None:
        raise LeaseLost(f"job {lease.job_id} attempt {lease.attempt}: lease lost")
    return bool(row[0])


# --- submitting -------------------------------------------------------------------------


def enqueue(
    db: Database,
    kind: str,
    spec: dict[str, Any],
    *,
    name: str | None = None,
    total_iterations: int | None = None,
    max_retries: int = 3,
    idempotency_key: str | None = None,
    request_hash: str | None = None,
    max_queued: int | None = None,
    now: float | None = None,
) -> tuple[Job, bool]:
    """Queue a job; returns (job, created). An Idempotency-Key replay returns the first job."""
    try:
        with db.write() as s:
            t = _now(s, now)
            check_room(s, 1, max_queued)
            job = new_job(kind, spec, t, name=name, total_iterations=total_iterations)
            job.max_retries = max_retries
            job.idempotency_key, job.request_hash = idempotency_key, request_hash
            s.add(job)
            s.flush()
            add_event(s, job.id, None, JobStatus.queued, 0, t, "submitted")
        return job, True
    except IntegrityError:
        if idempotency_key is None:
            raise
    return _replay(db, idempotency_key, request_hash), False


def check_room(s: Session, adding: int, max_queued: int | None) -> None:
    """QueueFull when `adding` more queued jobs would pass `max_queued` (None: no limit)."""
    if max_queued is None:
        return
    queued = s.scalar(select(func.count()).where(Job.status == JobStatus.queued)) or 0
    if queued + adding > max_queued:
        what = "" if adding == 1 else f" and {adding} more to add"
        raise QueueFull(f"{queued} jobs queued{what}; the limit is {max_queued}")


def new_job(kind: str, spec: dict[str, Any], t: float, **fields: Any) -> Job:
    """A queued job row, not yet added: attempt 0, no crash, no cancel; `fields` set others."""
    job = Job(
        kind=kind,
        spec=spec,
        status=JobStatus.queued,
        attempt=0,
        crash_count=0,
        max_retries=3,
        cancel_requested=False,
        iteration=0,
        created_at=t,
        updated_at=t,
    )
    for name, value in fields.items():
        setattr(job, name, value)
    return job


def _replay(db: Database, key: str, request_hash: str | None) -> Job:
    with db.read() as s:
        job = s.scalars(select(Job).where(Job.idempotency_key == key)).one()
    if job.request_hash != request_hash:
        raise IdempotencyConflict(f"Idempotency-Key {key!r} was used with another request body")
    return job


def request_cancel(db: Database, job_id: int, now: float | None = None) -> Job:
    """Cancel a queued job at once; flag a running one (its worker stops within an iteration)."""
    with db.write() as s:
        t = _now(s, now)
        # FOR UPDATE: on PostgreSQL a claim committing meanwhile is waited for and re-read,
        # not overwritten (SQLite's BEGIN IMMEDIATE already serializes the two)
        job = s.get(Job, job_id, with_for_update=True)
        if job is None:
            raise JobNotFound(f"no job {job_id}")
        if job.status in TERMINAL:
            raise JobFinished(f"job {job_id} already {job.status}")
        if job.status == JobStatus.queued:
            job.status, job.finished_at = JobStatus.cancelled, t
            add_event(s, job_id, JobStatus.queued, JobStatus.cancelled, job.attempt, t, "cancelled")
            cancel_dependents(s, job_id, JobStatus.cancelled, t)
        elif not job.cancel_requested:
            add_event(s, job_id, job.status, job.status, job.attempt, t, "cancel requested")
        job.cancel_requested, job.updated_at = True, t
    return job


# --- the worker's side ------------------------------------------------------------------


def claim(
    db: Database, worker_id: str, lease_s: float, now: float | None = None
) -> tuple[Lease, Job] | None:
    """Take the oldest queued job whose dependencies succeeded: one UPDATE ... RETURNING in a
    BEGIN IMMEDIATE transaction (PostgreSQL: FOR UPDATE SKIP LOCKED)."""
    token = secrets.token_hex(16)
    with db.write() as s:
        t = _now(s, now)
        row = s.execute(_claim_statement(worker_id, token, t, lease_s)).first()
        if row is None:
            return None
        job = Job(**row._asdict())
        add_event(s, job.id, JobStatus.queued, JobStatus.running, job.attempt, t, worker_id)
    return Lease(job.id, job.attempt, token), job


def _claim_statement(worker_id: str, token: str, t: float, lease_s: float) -> Any:
    oldest = (
        select(JOBS.c.id)
        .where(JOBS.c.status == JobStatus.queued.value, ~_waiting())
        .order_by(JOBS.c.id)
        .limit(1)
        .with_for_update(skip_locked=True)  # PostgreSQL; SQLite's write lock does this
        .scalar_subquery()
    )
    return (
        update(JOBS)
        .where(JOBS.c.id == oldest, JOBS.c.status == JobStatus.queued.value)
        .values(
            status=JobStatus.running.value,
            attempt=JOBS.c.attempt + 1,
            lease_token=token,
            lease_expires_at=t + lease_s,
            worker_id=worker_id,
            live_port=None,  # a previous attempt's live view is gone
            updated_at=t,
            started_at=func.coalesce(JOBS.c.started_at, t),
        )
        .returning(*JOBS.c)
    )


def _waiting() -> ColumnElement[bool]:
    """The candidate job (JOBS) needs a job that has not succeeded yet."""
    unmet = (
        select(DEPS.c.job_id)
        .join(NEEDED, NEEDED.c.id == DEPS.c.needs_job_id)
        .where(DEPS.c.job_id == JOBS.c.id, NEEDED.c.status != JobStatus.succeeded.value)
    )
    return unmet.exists()


def cancel_dependents(s: Session, job_id: int, cause: str, t: float) -> list[int]:
    """Cancel the queued jobs that need `job_id` (which ended `cause`: failed or cancelled),
    and theirs in turn; returns their ids. A running dependent cannot exist (it was claimed
    only after `job_id` succeeded)."""
    out: list[int] = []
    frontier = [job_id]
    while frontier:
        needed = frontier.pop()
        dependents = s.scalars(
            select(Job)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.needs_job_id == needed, Job.status == JobStatus.queued)
        ).all()
        for job in dependents:
            job.status, job.finished_at, job.updated_at = JobStatus.cancelled, t, t
            job.cancel_requested = True
            job.error = f"job {needed} it needs ended {cause}"
            add_event(s, job.id, JobStatus.queued, JobStatus.cancelled, job.attempt, t, job.error)
            out.append(job.id)
            frontier.append(job.id)
    return out


def heartbeat(db: Database, lease: Lease, lease_s: float, now: float | None = None) -> bool:
    """Extend the lease; returns True when a cancel was requested. Raises LeaseLost."""
    with db.write() as s:
        t = _now(s, now)
        return _touch(s, lease, t, lease_expires_at=t + lease_s)


def finish(
    db: Database,
    lease: Lease,
    status: JobStatus,
    *,
    error: str | None = None,
    result: dict[str, Any] | None = None,
    now: float | None = None,
) -> None:
    """End the attempt as succeeded, failed or cancelled (fenced)."""
    if status not in TERMINAL:
        raise ValueError(f"finish needs a terminal status, got {status}")
    with db.write() as s:
        t = _now(s, now)
        _touch(
            s,
            lease,
            t,
            status=status,
            error=error,
            result=result,
            finished_at=t,
            lease_token=None,
            lease_expires_at=None,
        )
        add_event(s, lease.job_id, JobStatus.running, status, lease.attempt, t, error)
        if status != JobStatus.succeeded:
            cancel_dependents(s, lease.job_id, status, t)


def release(db: Database, lease: Lease, reason: str, now: float | None = None) -> None:
    """Give the job back to the queue without counting a crash (worker shutting down)."""
    with db.write() as s:
        t = _now(s, now)
        _touch(s, lease, t, status=JobStatus.queued, lease_token=None, lease_expires_at=None)
        add_event(s, lease.job_id, JobStatus.running, JobStatus.queued, lease.attempt, t, reason)


def set_live_port(db: Database, lease: Lease, port: int | None, now: float | None = None) -> None:
    """Put the running attempt's live-view port on its job row (None: there is none now)."""
    with db.write() as s:
        _touch(s, lease, _now(s, now), live_port=port)


def record_metric(
    db: Database, lease: Lease, iteration: int, data: dict[str, Any], now: float | None = None
) -> bool:
    """Store one iteration's metrics; insert-or-ignore on (job, iteration). True if new."""
    with db.write() as s:
        t = _now(s, now)
        _touch(s, lease, t, iteration=iteration)
        values = {
            "job_id": lease.job_id,
            "iteration": iteration,
            "attempt": lease.attempt,
            "data": data,
            "created_at": t,
        }
        stmt = _insert_ignore(s, Metric, values, ["job_id", "iteration"])
        # preserve_rowcount: psycopg's rowcount of an INSERT is -1 (true) once SQLAlchemy
        # has closed the cursor; SQLite's stays. A replay must read 0 on both.
        result = s.execute(stmt, execution_options={"preserve_rowcount": True})
        return bool(cast(CursorResult[Any], result).rowcount)


def _insert_ignore(s: Session, model: type, values: dict[str, Any], keys: list[str]) -> Any:
    dialect = s.get_bind().dialect.name
    if dialect == "sqlite":
        from sqlalchemy.dialects.sqlite import insert as sqlite_insert

        return sqlite_insert(model).values(**values).on_conflict_do_nothing(index_elements=keys)
    if dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        return pg_insert(model).values(**values).on_conflict_do_nothing(index_elements=keys)
    return insert(model).values(**values)


def record_checkpoint(
    db: Database,
    lease: Lease,
    iteration: int,
    path: str,
    size: int,
    sha256: str,
    now: float | None = None,
) -> tuple[Checkpoint, str | None]:
    """Register a complete checkpoint file (after its atomic save); returns (row, replaced path).

    A row for the same iteration from an earlier attempt is replaced: the file
    it named is the caller's to delete.
    """
    with db.write() as s:
        t = _now(s, now)
        _touch(s, lease, t)
        old = s.scalars(
            select(Checkpoint).where(
                Checkpoint.job_id == lease.job_id, Checkpoint.iteration == iteration
            )
        ).first()
        replaced = old.path if old is not None and old.path != path else None
        if old is not None:
            s.delete(old)
            s.flush()
        row = Checkpoint(
            job_id=lease.job_id,
            iteration=iteration,
            attempt=lease.attempt,
            path=path,
            size=size,
            sha256=sha256,
            created_at=t,
        )
        s.add(row)
    return row, replaced


def prune_checkpoints(db: Database, lease: Lease, keep: int) -> list[str]:
    """Drop all but the newest `keep` checkpoint rows (0 keeps all), and those an unfinished
    job that needs this one names by iteration (a study's herd-gap point,
    `checkpoint_iteration`); returns their paths."""
    if keep <= 0:
        return []
    with db.write() as s:
        _touch(s, lease, _now(s, None))
        old = _unneeded_rows(s, lease.job_id, keep)
        paths = [c.path for c in old]
        if old:
            s.execute(delete(Checkpoint).where(Checkpoint.id.in_([c.id for c in old])))
    return paths


def drop_spared_checkpoints(db: Database, keep: int) -> list[str]:
    """Drop the checkpoint rows that `prune_checkpoints` spared once no job names them any
    more: of each ended job, all but its newest `keep` (0 keeps all) whose iteration no
    unfinished job that needs it names (a herd-gap point that ran, was cancelled or failed
    names none). Returns their paths, for the caller to remove after this commit. Unfenced:
    an ended job's checkpoints are written by no one."""
    if keep <= 0:
        return []
    with db.write() as s:
        over = s.scalars(
            select(Checkpoint.job_id)
            .join(Job, Job.id == Checkpoint.job_id)
            .where(Job.status.in_(TERMINAL))
            .group_by(Checkpoint.job_id)
            .having(func.count(Checkpoint.id) > keep)
        ).all()
        old = [c for job_id in over for c in _unneeded_rows(s, job_id, keep)]
        paths = [c.path for c in old]
        if old:
            s.execute(delete(Checkpoint).where(Checkpoint.id.in_([c.id for c in old])))
    return paths


def _unneeded_rows(s: Session, job_id: int, keep: int) -> list[Checkpoint]:
    """The job's checkpoint rows past its newest `keep` that no unfinished job needing it
    names by iteration."""
    spared = _named_iterations(s, job_id)
    rows = s.scalars(
        select(Checkpoint)
        .where(Checkpoint.job_id == job_id)
        .order_by(Checkpoint.iteration.desc())
        .offset(keep)
    ).all()
    return [c for c in rows if c.iteration not in spared]


def _named_iterations(s: Session, job_id: int) -> set[int]:
    """The checkpoint iterations of `job_id` that its unfinished dependents name."""
    specs = s.scalars(
        select(Job.spec)
        .join(JobDependency, JobDependency.job_id == Job.id)
        .where(JobDependency.needs_job_id == job_id, Job.status.not_in(TERMINAL))
    ).all()
    named = (spec.get("checkpoint_iteration") for spec in specs if isinstance(spec, dict))
    return {int(i) for i in named if i is not None}


def checkpoint_row_at(db: Database, job_id: int, iteration: int) -> Checkpoint | None:
    with db.read() as s:
        return s.scalars(
            select(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.iteration == iteration)
        ).first()


def record_artifact(
    db: Database,
    lease: Lease,
    name: str,
    path: str,
    size: int,
    sha256: str,
    content_type: str,
    now: float | None = None,
) -> Artifact:
    """Register an output file of the job (fenced; a re-run's file replaces the row)."""
    with db.write() as s:
        t = _now(s, now)
        _touch(s, lease, t)
        s.execute(delete(Artifact).where(Artifact.job_id == lease.job_id, Artifact.name == name))
        row = Artifact(
            job_id=lease.job_id,
            name=name,
            attempt=lease.attempt,
            path=path,
            size=size,
            sha256=sha256,
            content_type=content_type,
            created_at=t,
        )
        s.add(row)
    return row


def latest_checkpoint_row(db: Database, job_id: int) -> Checkpoint | None:
    with db.read() as s:
        return s.scalars(
            select(Checkpoint)
            .where(Checkpoint.job_id == job_id)
            .order_by(Checkpoint.iteration.desc())
            .limit(1)
        ).first()


def checkpoint_paths(db: Database, job_id: int) -> set[str]:
    """The data-root-relative paths of a job's registered checkpoints."""
    with db.read() as s:
        return set(s.scalars(select(Checkpoint.path).where(Checkpoint.job_id == job_id)))


def registered_bytes(db: Database) -> int:
    """Bytes of every registered checkpoint and artifact, all jobs (the data-dir quota's use)."""
    with db.read() as s:
        checkpoints = s.scalar(select(func.coalesce(func.sum(Checkpoint.size), 0)))
        artifacts = s.scalar(select(func.coalesce(func.sum(Artifact.size), 0)))
    return int(checkpoints or 0) + int(artifacts or 0)


# --- the reaper -------------------------------------------------------------------------


@dataclass(frozen=True)
class Reaped:
    job_id: int
    attempt: int
    new_status: JobStatus


def reap(
    db: Database, now: float | None = None, *, lease_s: float = DEFAULT_LEASE_S
) -> list[Reaped]:
    """Re-queue running jobs whose lease expired; fail them past their retry cap.

    A job with a cancel request is cancelled, never retried. Workers not alive
    (`worker_alive`, with the service's `lease_s`) are marked lost.
    """
    out: list[Reaped] = []
    with db.write() as s:
        t = _now(s, now)
        expired = s.scalars(
            select(Job)
            .where(Job.status == JobStatus.running, Job.lease_expires_at < t)
            # PostgreSQL: a row a worker is writing (heartbeat, finish) is left to the next
            # round, and a row it changed meanwhile is re-checked, never overwritten
            .with_for_update(skip_locked=True)
        ).all()
        for job in expired:
            out.append(_reap_one(s, job, t))
        s.execute(
            update(Worker)
            .where(Worker.state.not_in(GONE), Worker.last_seen_at < _seen_since(t, lease_s))
            .values(state=WorkerState.lost)
        )
    return out


def _reap_one(s: Session, job: Job, t: float) -> Reaped:
    crashes = job.crash_count + 1
    if job.cancel_requested:
        new, msg = JobStatus.cancelled, "cancelled (worker lost)"
    elif crashes > job.max_retries:
        new = JobStatus.failed
        msg = f"worker lost {crashes} times (lease expired); retry limit {job.max_retries} reached"
    else:
        new, msg = JobStatus.queued, f"lease expired (worker {job.worker_id} lost); re-queued"
    job.status, job.crash_count, job.updated_at = new, crashes, t
    job.lease_token, job.lease_expires_at, job.live_port = None, None, None
    if new != JobStatus.queued:
        job.finished_at = t
        job.error = msg if new == JobStatus.failed else job.error
    add_event(s, job.id, JobStatus.running, new, job.attempt, t, msg)
    if new != JobStatus.queued:
        cancel_dependents(s, job.id, new, t)
    return Reaped(job.id, job.attempt, new)


# --- workers ----------------------------------------------------------------------------


GONE = (WorkerState.stopped, WorkerState.lost)


def _seen_since(now: float, lease_s: float) -> float:
    """A live worker was seen at or after this time: it heartbeats every third of a lease, so
    one that missed a whole lease is gone (its job's lease has expired as well)."""
    return now - lease_s


def worker_alive(worker: Worker, now: float, lease_s: float) -> bool:
    """The one definition of a live worker: not stopped or lost, and seen within one lease."""
    return worker.state not in GONE and worker.last_seen_at >= _seen_since(now, lease_s)


def worker_seen(
    db: Database,
    worker_id: str,
    *,
    hostname: str,
    pid: int,
    state: WorkerState | str,
    job_id: int | None,
    now: float | None = None,
) -> None:
    """Upsert the worker's heartbeat row; `state` must be a WorkerState (or its value)."""
    state = WorkerState(state)
    with db.write() as s:
        t = _now(s, now)
        row = s.get(Worker, worker_id)
        if row is None:
            row = Worker(id=worker_id, hostname=hostname, pid=pid, started_at=t)
            s.add(row)
        row.state, row.job_id, row.last_seen_at = state, job_id, t
