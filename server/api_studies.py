"""REST routes of studies under /api/v1/studies: submit, list, one, cancel, the report.

A study is a StudySpec (worker/rl/study/spec.py, docs/studies.md) expanded into train and
evaluate jobs with dependencies (server/studies.py); workers run them like any job and
regenerate the report (DATA_DIR/studies/ID/report/, worker/study_report.py) after each
finished evaluation.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path as FsPath
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Header, HTTPException, Path, Query, Response, status
from fastapi.responses import FileResponse
from pydantic import BaseModel

from server import jobqueue, studies
from server.api import (
    API,
    BINARY,
    MAX_ID,
    body_hash,
    cancel_refusals,
    errors,
    mark_replayed,
    queue_refusals,
)
from server.db import Database
from server.deps import DataRootDep, DbDep, SettingsDep, require_token
from server.models import Study
from server.schemas import NO_NUL
from worker.rl.study.spec import StudyError, StudySpec

router = APIRouter(
    prefix=API, dependencies=[Depends(require_token)], responses=errors(400, 401, 503)
)
StudyId = Annotated[int, Path(ge=1, le=MAX_ID, description="study id")]
STUDY = errors(404, 422)
REPORT_FILE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,200}")
CONTENT_TYPES = {".json": "application/json", ".md": "text/markdown", ".png": "image/png"}


class StudyStep(BaseModel):
    """One step of the study and the job that runs it."""

    id: str
    kind: str
    env_id: str
    method: str
    seed: int
    source: str | None
    iteration: int | None = None
    """A herd-gap point's checkpoint iteration (kind `gap`)."""
    needs: list[str]
    job_id: int
    status: str
    attempt: int
    started_at: float | None
    finished_at: float | None


class StudyProgress(BaseModel):
    steps: int
    done: int
    by_status: dict[str, int]
    by_kind: dict[str, dict[str, int]]
    """kind -> {"done": succeeded steps, "total": steps}."""


class StudyPublic(BaseModel):
    id: int
    name: str
    status: str
    cancel_requested: bool
    created_at: float
    updated_at: float
    spec: dict[str, Any]
    progress: StudyProgress
    report_url: str
    report_steps: int
    """Succeeded steps the report counts (it is regenerated after each; equal to
    progress.done once it caught up)."""
    steps: list[StudyStep] | None = None
    """The steps and their jobs (GET /studies/{id} only)."""


class StudiesPublic(BaseModel):
    items: list[StudyPublic]
    count: int
    limit: int
    offset: int


def _progress(rows: list[studies.StudyJob]) -> StudyProgress:
    by_kind: dict[str, dict[str, int]] = {}
    for r in rows:
        k = by_kind.setdefault(r.step.kind, {"done": 0, "total": 0})
        k["total"] += 1
        k["done"] += r.job.status == "succeeded"
    by_status = Counter(r.job.status for r in rows)
    done = by_status.get("succeeded", 0)
    return StudyProgress(steps=len(rows), done=done, by_status=by_status, by_kind=by_kind)


def study_public(db: Database, study: Study, with_steps: bool) -> StudyPublic:
    rows = studies.study_jobs(db, study)
    steps = [
        StudyStep(
            id=r.step.id,
            kind=r.step.kind,
            env_id=r.step.env_id,
            method=r.step.method,
            seed=r.step.seed,
            source=r.step.source,
            iteration=r.step.iteration,
            needs=list(r.step.needs),
            job_id=r.job.id,
            status=r.job.status,
            attempt=r.job.attempt,
            started_at=r.job.started_at,
            finished_at=r.job.finished_at,
        )
        for r in rows
    ]
    return StudyPublic(
        id=study.id,
        name=study.name,
        status=studies.study_status(study, [r.job.status for r in rows]),
        cancel_requested=study.cancel_requested,
        created_at=study.created_at,
        updated_at=study.updated_at,
        spec=study.spec,
        progress=_progress(rows),
        report_url=f"{API}/studies/{study.id}/report",
        report_steps=study.reported_steps,
        steps=steps if with_steps else None,
    )


def _get(db: Database, study_id: int) -> Study:
    try:
        return studies.get_study(db, study_id)
    except jobqueue.JobNotFound as e:
        raise HTTPException(404, detail=str(e)) from e


def _invalid(e: StudyError) -> HTTPException:
    loc: list[str | int] = ["body", *e.path.split(".")]
    return HTTPException(422, detail=[{"loc": loc, "msg": e.message, "type": "value_error"}])


@router.post(
    "/studies",
    status_code=status.HTTP_201_CREATED,
    response_model=StudyPublic,
    tags=["studies"],
    responses={200: {"model": StudyPublic, "description": "replayed"}, **errors(413, 422, 429)},
)
def submit_study(
    payload: Annotated[dict[str, Any], Body(description="a study spec (docs/studies.md)")],
    db: DbDep,
    settings: SettingsDep,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200, pattern=NO_NUL)] = None,
) -> StudyPublic:
    """Queue a study: a job per step (train, evaluate, cross), each after the jobs it needs.
    A bad field is a 422 whose `loc` is its path in the spec (`train.batch_size`)."""
    try:
        spec = StudySpec.from_dict(payload)
    except StudyError as e:
        raise _invalid(e) from e
    with queue_refusals():
        study, created = studies.create_study(
            db,
            spec,
            max_retries=settings.max_retries,
            idempotency_key=idempotency_key,
            request_hash=body_hash(payload),
            max_queued=settings.max_queued_jobs,
        )
    mark_replayed(response, created)
    return study_public(db, study, with_steps=True)


@router.get("/studies", response_model=StudiesPublic, tags=["studies"], responses=errors(422))
def list_studies(
    db: DbDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> StudiesPublic:
    """Studies, newest first, with their status and progress (no steps)."""
    rows, count = studies.list_studies(db, limit, offset)
    items = [study_public(db, s, with_steps=False) for s in rows]
    return StudiesPublic(items=items, count=count, limit=limit, offset=offset)


@router.get("/studies/{study_id}", response_model=StudyPublic, tags=["studies"], responses=STUDY)
def get_study(study_id: StudyId, db: DbDep) -> StudyPublic:
    """One study: its status, progress and every step with its job."""
    return study_public(db, _get(db, study_id), with_steps=True)


@router.post(
    "/studies/{study_id}/cancel",
    response_model=StudyPublic,
    tags=["studies"],
    responses=errors(404, 409, 422),
)
def cancel_study(study_id: StudyId, db: DbDep) -> StudyPublic:
    """Cancel every unfinished job of the study. 409 when all have ended."""
    with cancel_refusals():
        study = studies.cancel_study(db, study_id)
    return study_public(db, study, with_steps=True)


def report_dir(root: FsPath, study_id: int) -> FsPath:
    return root / "studies" / str(study_id) / "report"


@router.get("/studies/{study_id}/report", tags=["studies"], responses=STUDY)
def study_report(study_id: StudyId, db: DbDep, root: DataRootDep) -> dict[str, Any]:
    """The report as JSON (report.json: Table 1, comparisons, cross-validation, progress)
    and its files; 404 until the first evaluation finished."""
    _get(db, study_id)
    folder = report_dir(root, study_id)
    path = folder / "report.json"
    if not path.is_file():
        raise HTTPException(404, detail=f"study {study_id} has no report yet")
    files = sorted(p.name for p in folder.iterdir() if p.is_file() and _servable(p.name))
    base = f"{API}/studies/{study_id}/report/files"
    return {
        "report": json.loads(path.read_text()),
        "updated_at": path.stat().st_mtime,
        "files": {name: f"{base}/{name}" for name in files},
    }


def _servable(name: str) -> bool:
    return bool(REPORT_FILE.fullmatch(name)) and FsPath(name).suffix in CONTENT_TYPES


@router.get(
    "/studies/{study_id}/report/files/{name}",
    tags=["studies"],
    response_class=FileResponse,
    responses={200: BINARY, **STUDY},
)
def study_report_file(
    study_id: StudyId,
    name: Annotated[str, Path(max_length=200)],
    db: DbDep,
    root: DataRootDep,
) -> FileResponse:
    """One file of the report (report.md, report.json, the PNGs); `curl -OJ` keeps its name."""
    _get(db, study_id)
    folder = report_dir(root, study_id)
    path = folder / name
    if not _servable(name) or path.is_symlink() or not path.is_file():
        raise HTTPException(404, detail=f"study {study_id}'s report has no file {name!r}")
    media = CONTENT_TYPES[path.suffix]
    return FileResponse(path, filename=f"study-{study_id}-{name}", media_type=media)
