"""REST routes under /api/v1: jobs, their metrics, checkpoints and artifacts, workers."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Header, HTTPException, Path, Query, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict
from sqlalchemy import func, select, text

from server import jobqueue
from server.db import Database
from server.deps import DataRootDep, DbDep, SettingsDep, require_token
from server.files import FileMismatch, UnsafePath, verified_file
from server.models import Artifact, Checkpoint, Job, JobEvent, JobKind, JobStatus, Metric, Worker
from server.schemas import (
    NO_NUL,
    ArtifactPublic,
    CheckpointPublic,
    EvaluateJobCreate,
    EventPublic,
    Health,
    JobCreate,
    JobPublic,
    JobsPublic,
    MetricPublic,
    MetricsPublic,
    Progress,
    TrainJobCreate,
    WorkerPublic,
)
from server.specs import evaluate_spec, train_spec

API = "/api/v1"


class Message(BaseModel):
    """Every error body but a field-validation 422: `{"detail": "what went wrong"}`."""

    detail: str


class FieldError(BaseModel):
    """One entry of a validation 422: where (`loc`), what (`msg`, `type`)."""

    model_config = ConfigDict(extra="allow")
    loc: list[str | int]
    msg: str
    type: str


class Invalid(BaseModel):
    """422: the field errors, or a message (an Idempotency-Key reused with another body)."""

    detail: list[FieldError] | str


ERRORS = {
    400: "Host header not in ROLAH_ALLOWED_HOSTS",
    401: "missing, malformed or wrong bearer token",
    403: "the registered file is outside the data dir or a symlink",
    404: "no such job, or nothing of that id under it",
    409: "the job has already finished",
    410: "the registered file is gone or no longer matches its sha256",
    413: "request body over ROLAH_MAX_BODY_BYTES",
    422: "invalid parameters or body",
    429: "queue full (ROLAH_MAX_QUEUED_JOBS); see Retry-After",
    502: "the job's live view does not answer",
    503: "database busy; see Retry-After",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` for these statuses, so the schema lists every status a route gives
    (tests/integration/test_api_fuzz.py checks each response against it)."""
    return {c: {"model": Invalid if c == 422 else Message, "description": ERRORS[c]} for c in codes}


BINARY = {
    "description": "the file's bytes",
    "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
}
JOB = errors(404, 422)
FILE = {200: BINARY, **errors(403, 404, 410, 422)}
REPLAYED = {"model": JobPublic, "description": "replayed: same Idempotency-Key and body"}
public = APIRouter(prefix=API, responses=errors(503))
router = APIRouter(
    prefix=API, dependencies=[Depends(require_token)], responses=errors(400, 401, 503)
)

MAX_ID = 2**63 - 1  # SQLite INTEGER; larger ids are a 422, not an overflow
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="job id")]


def job_public(job: Job) -> JobPublic:
    total = job.total_iterations
    fraction = round(job.iteration / total, 4) if total else None
    return JobPublic(
        id=job.id,
        kind=job.kind,
        name=job.name,
        status=job.status,
        spec=job.spec,
        attempt=job.attempt,
        crash_count=job.crash_count,
        max_retries=job.max_retries,
        progress=Progress(iteration=job.iteration, total=total, fraction=fraction),
        worker_id=job.worker_id,
        cancel_requested=job.cancel_requested,
        error=job.error,
        result=job.result,
        created_at=job.created_at,
        updated_at=job.updated_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        lease_expires_at=job.lease_expires_at,
        study_id=job.study_id,
        study_step=job.study_step,
    )


def _get_job(db: Database, job_id: JobId) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no job {job_id}")
    return job


@public.get("/health", response_model=Health, tags=["service"])
def health(db: DbDep) -> Health:
    """Liveness and database reachability; the only route without auth."""
    from server import __version__

    with db.read() as s:
        s.execute(text("SELECT 1"))
    return Health(status="ok", database="ok", version=__version__)


@router.post(
    "/jobs",
    status_code=status.HTTP_201_CREATED,
    response_model=JobPublic,
    tags=["jobs"],
    responses={200: REPLAYED, **errors(413, 422, 429)},
)
def submit_job(
    payload: Annotated[JobCreate, Body()],
    db: DbDep,
    settings: SettingsDep,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200, pattern=NO_NUL)] = None,
) -> JobPublic:
    """Queue a `train` or an `evaluate` job. Same Idempotency-Key and body: the same job."""
    if isinstance(payload, TrainJobCreate):
        spec, total = train_spec(payload.config), payload.config.iterations
    else:
        spec, total = evaluate_spec(db, payload, settings.ensure_data_dir()), None
    with queue_refusals():
        job, created = jobqueue.enqueue(
            db,
            payload.kind,
            spec,
            name=payload.name,
            total_iterations=total,
            max_retries=settings.max_retries,
            idempotency_key=idempotency_key,
            request_hash=body_hash(payload.model_dump(mode="json")),
            max_queued=settings.max_queued_jobs,
        )
    mark_replayed(response, created)
    return job_public(job)


def body_hash(body: Any) -> str:
    """What an Idempotency-Key replay must match: the body's canonical JSON, hashed."""
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


@contextlib.contextmanager
def queue_refusals() -> Iterator[None]:
    """A full queue as a 429 with Retry-After; an Idempotency-Key reused with another body as
    a 422."""
    try:
        yield
    except jobqueue.QueueFull as e:
        raise HTTPException(429, detail=str(e), headers={"Retry-After": "30"}) from e
    except jobqueue.IdempotencyConflict as e:
        raise HTTPException(422, detail=str(e)) from e


def mark_replayed(response: Response, created: bool) -> None:
    """An Idempotency-Key replay answers 200 (not 201) with Idempotent-Replayed: true."""
    if not created:
        response.status_code = status.HTTP_200_OK
        response.headers["Idempotent-Replayed"] = "true"


@router.get("/jobs", response_model=JobsPublic, tags=["jobs"], responses=errors(422))
def list_jobs(
    db: DbDep,
    status_: Annotated[JobStatus | None, Query(alias="status")] = None,
    kind: JobKind | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> JobsPublic:
    """Jobs, newest first, optionally filtered by status and kind."""
    where = []
    if status_ is not None:
        where.append(Job.status == status_)
    if kind is not None:
        where.append(Job.kind == kind)
    with db.read() as s:
        count = s.scalar(select(func.count()).select_from(Job).where(*where)) or 0
        jobs = s.scalars(
            select(Job).where(*where).order_by(Job.id.desc()).limit(limit).offset(offset)
        ).all()
    return JobsPublic(items=[job_public(j) for j in jobs], count=count, limit=limit, offset=offset)


@router.get("/jobs/{job_id}", response_model=JobPublic, tags=["jobs"], responses=JOB)
def get_job(job_id: JobId, db: DbDep) -> JobPublic:
    """One job: status, progress, attempt, timings, error, result."""
    return job_public(_get_job(db, job_id))


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobPublic,
    tags=["jobs"],
    responses=errors(404, 409, 422),
)
def cancel_job(job_id: JobId, db: DbDep) -> JobPublic:
    """Cancel: a queued job at once, a running one within an iteration. 409 if finished."""
    with cancel_refusals():
        return job_public(jobqueue.request_cancel(db, job_id))


@contextlib.contextmanager
def cancel_refusals() -> Iterator[None]:
    """No such job or study: 404; all of it already ended: 409."""
    try:
        yield
    except jobqueue.JobNotFound as e:
        raise HTTPException(404, detail=str(e)) from e
    except jobqueue.JobFinished as e:
        raise HTTPException(409, detail=str(e)) from e


@router.get("/jobs/{job_id}/live", tags=["jobs"], responses=JOB)
def job_live(job_id: JobId, db: DbDep) -> dict[str, Any]:
    """Whether the job's viser live view is up; `url` is where the API proxies it."""
    job = _get_job(db, job_id)
    available = job.status == JobStatus.running and job.live_port is not None
    return {"available": available, "url": f"/jobs/{job_id}/live/" if available else None}


@router.get("/jobs/{job_id}/events", response_model=list[EventPublic], tags=["jobs"], responses=JOB)
def job_events(job_id: JobId, db: DbDep) -> list[EventPublic]:
    """Every status transition of the job, oldest first."""
    _get_job(db, job_id)
    with db.read() as s:
        rows = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id))
        return [EventPublic.model_validate(r, from_attributes=True) for r in rows]


@router.get("/jobs/{job_id}/metrics", response_model=MetricsPublic, tags=["metrics"], responses=JOB)
def job_metrics(
    job_id: JobId,
    db: DbDep,
    after: Annotated[int, Query(ge=0, le=10**9)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
) -> MetricsPublic:
    """Per-iteration records with iteration > `after`, oldest first."""
    _get_job(db, job_id)
    with db.read() as s:
        rows = s.scalars(
            select(Metric)
            .where(Metric.job_id == job_id, Metric.iteration > after)
            .order_by(Metric.iteration)
            .limit(limit)
        ).all()
    items = [MetricPublic.model_validate(r, from_attributes=True) for r in rows]
    return MetricsPublic(items=items, next_after=items[-1].iteration if items else None)


def _checkpoint_public(c: Checkpoint) -> CheckpointPublic:
    return CheckpointPublic(
        id=c.id,
        job_id=c.job_id,
        iteration=c.iteration,
        attempt=c.attempt,
        size=c.size,
        sha256=c.sha256,
        created_at=c.created_at,
        download_url=f"{API}/jobs/{c.job_id}/checkpoints/{c.iteration}",
    )


@router.get(
    "/jobs/{job_id}/checkpoints",
    response_model=list[CheckpointPublic],
    tags=["files"],
    responses=JOB,
)
def list_checkpoints(job_id: JobId, db: DbDep) -> list[CheckpointPublic]:
    """The job's complete checkpoints, by iteration."""
    _get_job(db, job_id)
    with db.read() as s:
        rows = s.scalars(
            select(Checkpoint).where(Checkpoint.job_id == job_id).order_by(Checkpoint.iteration)
        ).all()
    return [_checkpoint_public(c) for c in rows]


def _send(root: DataRootDep, path: str, size: int, sha256: str, filename: str) -> FileResponse:
    try:
        full = verified_file(root, path, size, sha256)
    except UnsafePath as e:
        raise HTTPException(403, detail=f"refusing to serve this file: {e}") from e
    except FileMismatch as e:
        raise HTTPException(410, detail=f"file no longer matches its record: {e}") from e
    return FileResponse(
        full,
        filename=filename,
        media_type="application/octet-stream",
        headers={"X-Checkpoint-SHA256": sha256, "ETag": f'"{sha256}"'},
    )


def _checkpoint_download(root: DataRootDep, c: Checkpoint | None, what: str) -> FileResponse:
    if c is None:
        raise HTTPException(404, detail=what)
    name = f"job-{c.job_id}-iter-{c.iteration:04d}.pt"
    return _send(root, c.path, c.size, c.sha256, name)


@router.get(
    "/jobs/{job_id}/checkpoints/latest",
    tags=["files"],
    response_class=FileResponse,
    responses=FILE,
)
def download_latest_checkpoint(job_id: JobId, db: DbDep, root: DataRootDep) -> FileResponse:
    """The newest checkpoint; `curl -OJ` saves it as job-ID-iter-NNNN.pt."""
    _get_job(db, job_id)
    c = jobqueue.latest_checkpoint_row(db, job_id)
    return _checkpoint_download(root, c, f"job {job_id} has no checkpoint yet")


@router.get(
    "/jobs/{job_id}/checkpoints/{iteration}",
    tags=["files"],
    response_class=FileResponse,
    responses=FILE,
)
def download_checkpoint(
    job_id: JobId, iteration: Annotated[int, Path(ge=0, le=MAX_ID)], db: DbDep, root: DataRootDep
) -> FileResponse:
    """The checkpoint written after `iteration`; sha256 in X-Checkpoint-SHA256."""
    _get_job(db, job_id)
    with db.read() as s:
        c = s.scalars(
            select(Checkpoint).where(Checkpoint.job_id == job_id, Checkpoint.iteration == iteration)
        ).first()
    return _checkpoint_download(root, c, f"job {job_id} has no checkpoint at iteration {iteration}")


def _artifact_public(a: Artifact) -> ArtifactPublic:
    return ArtifactPublic(
        id=a.id,
        job_id=a.job_id,
        name=a.name,
        content_type=a.content_type,
        size=a.size,
        sha256=a.sha256,
        created_at=a.created_at,
        download_url=f"{API}/jobs/{a.job_id}/artifacts/{a.id}",
    )


@router.get(
    "/jobs/{job_id}/artifacts",
    response_model=list[ArtifactPublic],
    tags=["files"],
    responses=JOB,
)
def list_artifacts(job_id: JobId, db: DbDep) -> list[ArtifactPublic]:
    """Output files of the job (evaluation results, plots, videos)."""
    _get_job(db, job_id)
    with db.read() as s:
        rows = s.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.id))
        return [_artifact_public(a) for a in rows]


@router.get(
    "/jobs/{job_id}/artifacts/{artifact_id}",
    tags=["files"],
    response_class=FileResponse,
    responses=FILE,
)
def download_artifact(
    job_id: JobId, artifact_id: Annotated[int, Path(ge=1, le=MAX_ID)], db: DbDep, root: DataRootDep
) -> FileResponse:
    """One artifact by id (ids of other jobs' artifacts are 404 here)."""
    _get_job(db, job_id)
    with db.read() as s:
        a = s.get(Artifact, artifact_id)
    if a is None or a.job_id != job_id:
        raise HTTPException(404, detail=f"job {job_id} has no artifact {artifact_id}")
    return _send(root, a.path, a.size, a.sha256, f"job-{job_id}-{a.name}")


@router.get("/workers", response_model=list[WorkerPublic], tags=["service"])
def list_workers(db: DbDep, settings: SettingsDep) -> list[WorkerPublic]:
    """Worker processes and their last heartbeat; `alive`: not stopped or lost, and seen within
    one lease (the reaper marks the others lost)."""
    now = jobqueue.db_now(db)  # the clock the heartbeats were written with
    with db.read() as s:
        rows = s.scalars(select(Worker).order_by(Worker.started_at)).all()
    return [_worker_public(w, now, settings.lease_s) for w in rows]


def _worker_public(w: Worker, now: float, lease_s: float) -> WorkerPublic:
    alive = jobqueue.worker_alive(w, now, lease_s)
    data: dict[str, Any] = {c: getattr(w, c) for c in WorkerPublic.model_fields if c != "alive"}
    return WorkerPublic(**data, alive=alive)


__all__ = ["public", "router", "EvaluateJobCreate"]
