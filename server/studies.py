"""Studies in the store: a StudySpec expanded into jobs with dependencies, in one transaction.

Every step of the study's plan (worker/rl/study/steps.py) becomes one job, in the plan's
topological order, with `study_id`, `study_step` and a `job_dependencies` row per step it
needs; the queue (server/jobqueue.py) claims a job only after the jobs it needs succeeded.

- a train step: a `train` job whose spec is the run's full TrainConfig (as POST /jobs);
- an evaluate or cross step: an `evaluate` job naming its agent by the train job whose final
  checkpoint it takes (`checkpoint_of_job`; cross: also `cross_herd_of_job`), resolved by
  the worker when it runs, after that job succeeded;
- a herd-gap point (`gap`): an `evaluate` job naming the train job and the iteration of
  the checkpoint it takes (`checkpoint_iteration`); the train job keeps that checkpoint
  past keep_checkpoints while the point's job is unfinished (jobqueue.prune_checkpoints).

A study's status is its jobs' (`study_status`); cancelling it cancels every unfinished job.
Imports no FastAPI and no MuJoCo.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, insert, select, update
from sqlalchemy.exc import IntegrityError

from server import jobqueue
from server.db import Database
from server.models import TERMINAL, Job, JobDependency, JobKind, JobStatus, Study
from worker.rl.config import TrainConfig
from worker.rl.study.spec import StudySpec
from worker.rl.study.steps import Step, expand, topological_order


@dataclass(frozen=True)
class StudyJob:
    """One step of a study and the job that runs it."""

    step: Step
    job: Job


def study_steps(study: Study) -> list[Step]:
    """The study's steps (its plan, recomputed from its stored spec: the same spec gives the
    same steps and ids)."""
    return topological_order(expand(StudySpec.from_dict(study.spec)))


def job_spec(step: Step, job_ids: dict[str, int]) -> dict[str, Any]:
    """The spec of the job that runs `step`; `job_ids` maps the steps it needs to jobs."""
    if step.kind == "train":
        config = TrainConfig.from_dict({**step.config, "num_procs": 1}).validate().to_dict()
        config.pop("num_procs", None)  # the worker chooses (its share of the cores)
        return config
    spec: dict[str, Any] = {
        "checkpoint_of_job": job_ids[step.needs[0]],
        "tests": dict(step.config),
    }
    if step.kind == "cross":
        spec["cross_herd_of_job"] = job_ids[step.needs[1]]
    if step.kind == "gap":
        spec["checkpoint_iteration"] = step.iteration
    return spec


def create_study(
    db: Database,
    spec: StudySpec,
    *,
    max_retries: int = 3,
    idempotency_key: str | None = None,
    request_hash: str | None = None,
    max_queued: int | None = None,
    now: float | None = None,
) -> tuple[Study, bool]:
    """Store the study and queue its jobs; returns (study, created). An Idempotency-Key
    replay with the same body returns the first study; another body: IdempotencyConflict."""
    t = jobqueue.db_now(db) if now is None else now
    steps = topological_order(expand(spec))
    try:
        with db.write() as s:
            jobqueue.check_room(s, len(steps), max_queued)
            study = Study(
                name=spec.name,
                spec=spec.to_dict(),
                cancel_requested=False,
                reported_steps=0,
                idempotency_key=idempotency_key,
                request_hash=request_hash,
                created_at=t,
                updated_at=t,
            )
            s.add(study)
            s.flush()
            job_ids: dict[str, int] = {}
            for step in steps:
                job = _step_job(study.id, step, job_ids, max_retries, t)
                s.add(job)
                s.flush()
                job_ids[step.id] = job.id
                jobqueue.add_event(s, job.id, None, JobStatus.queued, 0, t, f"study {study.id}")
                for need in step.needs:
                    s.execute(
                        insert(JobDependency), {"job_id": job.id, "needs_job_id": job_ids[need]}
                    )
        return study, True
    except IntegrityError:
        if idempotency_key is None:
            raise
    return _replay(db, idempotency_key, request_hash), False


def _step_job(study_id: int, step: Step, job_ids: dict[str, int], retries: int, t: float) -> Job:
    kind = JobKind.train if step.kind == "train" else JobKind.evaluate
    total = int(step.config["iterations"]) if step.kind == "train" else None
    return jobqueue.new_job(
        kind,
        job_spec(step, job_ids),
        t,
        name=step.id,
        max_retries=retries,
        total_iterations=total,
        study_id=study_id,
        study_step=step.id,
    )


def _replay(db: Database, key: str, request_hash: str | None) -> Study:
    with db.read() as s:
        study = s.scalars(select(Study).where(Study.idempotency_key == key)).one()
    if study.request_hash != request_hash:
        raise jobqueue.IdempotencyConflict(
            f"Idempotency-Key {key!r} was used with another request body"
        )
    return study


def get_study(db: Database, study_id: int) -> Study:
    with db.read() as s:
        study = s.get(Study, study_id)
    if study is None:
        raise jobqueue.JobNotFound(f"no study {study_id}")
    return study


def study_jobs(db: Database, study: Study, steps: list[Step] | None = None) -> list[StudyJob]:
    """The study's steps (`steps`: already expanded) with their jobs, in the plan's order."""
    with db.read() as s:
        jobs = {j.study_step: j for j in s.scalars(select(Job).where(Job.study_id == study.id))}
    steps = study_steps(study) if steps is None else steps
    return [StudyJob(step, jobs[step.id]) for step in steps if step.id in jobs]


def study_status(study: Study, statuses: list[str]) -> str:
    """queued (nothing started), running, succeeded (every job), failed (all ended, one
    failed) or cancelled (all ended after a cancel, or one cancelled)."""
    count = Counter(statuses)
    if count[JobStatus.running] or (count[JobStatus.queued] and len(count) > 1):
        return JobStatus.running
    if count[JobStatus.queued]:
        return JobStatus.queued
    if statuses and count[JobStatus.succeeded] == len(statuses):
        return JobStatus.succeeded
    if study.cancel_requested or not count[JobStatus.failed]:
        return JobStatus.cancelled
    return JobStatus.failed


def cancel_study(db: Database, study_id: int, now: float | None = None) -> Study:
    """Flag the study and cancel each of its unfinished jobs (queued: at once; running:
    within an iteration). JobFinished when every job had already ended."""
    t = jobqueue.db_now(db) if now is None else now
    with db.write() as s:
        study = s.get(Study, study_id)
        if study is None:
            raise jobqueue.JobNotFound(f"no study {study_id}")
        open_ids = list(
            s.scalars(select(Job.id).where(Job.study_id == study_id, Job.status.not_in(TERMINAL)))
        )
        if not open_ids:
            raise jobqueue.JobFinished(f"study {study_id} has no unfinished job")
        study.cancel_requested, study.updated_at = True, t
    for job_id in open_ids:
        # JobFinished: ended meanwhile, or cancelled with a job it needed
        with contextlib.suppress(jobqueue.JobFinished):
            jobqueue.request_cancel(db, job_id, now=t)
    return get_study(db, study_id)


def list_studies(db: Database, limit: int, offset: int) -> tuple[list[Study], int]:
    with db.read() as s:
        count = s.scalar(select(func.count()).select_from(Study)) or 0
        rows = s.scalars(select(Study).order_by(Study.id.desc()).limit(limit).offset(offset))
        return list(rows), count


def succeeded_steps() -> Any:
    """The number of the study's (Study) succeeded jobs, as a correlated subquery."""
    return (
        select(func.count())
        .select_from(Job)
        .where(Job.study_id == Study.id, Job.status == JobStatus.succeeded)
        .scalar_subquery()
    )


def stale_reports(db: Database, limit: int = 10) -> list[int]:
    """Studies whose report counts fewer succeeded steps than they have (a worker died between
    a job's finish and its report), oldest first."""
    with db.read() as s:
        rows = s.scalars(
            select(Study.id)
            .where(Study.reported_steps < succeeded_steps())
            .order_by(Study.id)
            .limit(limit)
        )
        return list(rows)


def mark_reported(db: Database, study_id: int, steps: int) -> None:
    """The report now counts `steps` succeeded steps (never lowered: reports only grow)."""
    with db.write() as s:
        s.execute(
            update(Study)
            .where(Study.id == study_id, Study.reported_steps < steps)
            .values(reported_steps=steps)
        )
