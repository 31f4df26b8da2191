"""A service study's report: DATA_DIR/studies/ID/ kept as a study directory
(worker/rl/study/local.py's StudyDir) filled from the database, and its report regenerated.

    DATA_DIR/studies/ID/study.json, steps.json    the spec and its plan
    DATA_DIR/studies/ID/steps/<id>.json           a record per succeeded step (the database
                                                  is the truth: records of steps that are
                                                  not succeeded are removed)
    DATA_DIR/studies/ID/report/                   report.md, report.json, the PNGs

Regenerated after each study job finished and by idle workers for stale reports (a worker
killed between a job's finish and its report). An evaluation record points at its job's
results.json artifact; a train step's job gets
its metrics.jsonl (from the metrics table) beside its checkpoints, where the report reads
the herd diagnostics. So `write_study_report` gives the same tables as `rolah study run`
for the same spec. One writer at a time: an exclusive flock on DATA_DIR/studies/ID/.lock
(two workers finishing evaluations at once: the second waits, then sees both).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server import studies
from server.db import Database
from server.models import Artifact, Job, JobStatus, Metric
from worker.rl.study.local import StudyDir, write_study_report
from worker.rl.study.spec import StudySpec
from worker.rl.study.steps import Step


def study_dir(root: Path, study_id: int) -> Path:
    return root / "studies" / str(study_id)


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def refresh_report(db: Database, root: Path, study_id: int) -> dict[str, Any] | None:
    """Sync the study directory's records with its jobs and regenerate the report; None
    before any evaluation finished. Run after a study job finished (worker/runner.py), and
    by idle workers for every study whose report is stale (`studies.stale_reports`)."""
    folder = study_dir(root, study_id)
    with _locked(folder):
        study = studies.get_study(db, study_id)  # read under the lock: a later writer sees more
        sd = StudyDir(folder)
        rows = studies.study_jobs(db, study, sd.write_plan(StudySpec.from_dict(study.spec)))
        succeeded = 0
        for r in rows:
            if r.job.status == JobStatus.succeeded:
                succeeded += 1
                _write_record(db, root, sd, r.step, r.job)
            else:
                with contextlib.suppress(FileNotFoundError):
                    sd.record_path(r.step).unlink()
        report = write_study_report(folder)
        studies.mark_reported(db, study_id, succeeded)
        return report


def _write_record(db: Database, root: Path, sd: StudyDir, step: Step, job: Job) -> None:
    """The succeeded step's record, unless it is there for this attempt already."""
    held = sd.record(step)
    if held is not None and (held.get("job_id"), held.get("attempt")) == (job.id, job.attempt):
        return
    wall = (job.finished_at or 0.0) - (job.started_at or 0.0)
    body: dict[str, Any] = {"job_id": job.id, "attempt": job.attempt}
    if step.kind == "train":
        export_metrics(db, job.id, root / "jobs" / str(job.id) / "metrics.jsonl")
    else:
        results = _results_artifact(db, job.id)
        if results is None:
            raise RuntimeError(f"job {job.id} succeeded without a results.json artifact")
        body["results"] = os.path.relpath(root / results, sd.root)
    sd.write_record(step, body, wall)


def _results_artifact(db: Database, job_id: int) -> str | None:
    with db.read() as s:
        return s.scalar(
            select(Artifact.path).where(Artifact.job_id == job_id, Artifact.name == "results.json")
        )


def export_metrics(db: Database, job_id: int, path: Path) -> None:
    """The job's metrics rows as metrics.jsonl (rolah train's format), once: a succeeded
    job's metrics do not change."""
    if path.is_file():
        return
    with db.read() as s:
        rows = s.scalars(
            select(Metric.data).where(Metric.job_id == job_id).order_by(Metric.iteration)
        ).all()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(d) + "\n" for d in rows))
    os.replace(tmp, path)
