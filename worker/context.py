"""One attempt of one job as the worker sees it, and the effects every part of a job shares.

`JobContext` carries the attempt's lease, settings and stop signals; the job
runners (`worker.jobs`) and the live view (`worker.live.job`) both take one.
Their writes go through the fenced queue functions, each wrapped in
`retry_while_busy` (a busy SQLite, a PostgreSQL restart); files become the
job's artifacts through `register_artifacts`, which refuses them (`DiskFull`)
past the data-dir quota.
"""

from __future__ import annotations

import itertools
import logging
import mimetypes
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ParamSpec, TypeVar

from sqlalchemy.exc import DBAPIError

from server import jobqueue
from server.db import Database, is_transient
from server.files import sha256_file
from server.models import Job
from server.settings import Settings

T = TypeVar("T")
P = ParamSpec("P")
RETRY_S = 60.0
"""How long a queue call is retried while the database is busy or unreachable (a PostgreSQL
restart takes seconds); then its error is raised."""
log = logging.getLogger("rolah.worker")


class Cancelled(Exception):
    """The job's cancel flag was seen."""


class Stopping(Exception):
    """The worker was asked to stop (SIGTERM/SIGINT); the job goes back to the queue."""


class DiskFull(RuntimeError):
    """Too little free disk to write a checkpoint safely, or the data-dir quota is reached."""


def retry_while_busy(call: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """Run a queue call, retrying with backoff (0.25 s doubling, at most 2 s) for RETRY_S
    while the error is transient (`server.db.is_transient`: SQLite busy past busy_timeout,
    a PostgreSQL connection lost or refused, a statement cut by a timeout); any other error,
    or one that lasts, is raised. The queue's writes are fenced and idempotent, so a write
    whose commit went through before the connection broke is harmless to repeat."""
    deadline = time.monotonic() + RETRY_S
    for attempt in itertools.count():
        try:
            return call(*args, **kwargs)
        except DBAPIError as e:
            if not is_transient(e) or time.monotonic() >= deadline:
                raise
            pause = min(0.25 * 2**attempt, 2.0)
            first = str(e.orig).strip().splitlines()[0] if str(e.orig).strip() else type(e)
            log.warning("database busy or unreachable (%s); retrying in %.2f s", first, pause)
            time.sleep(pause)
    raise AssertionError("unreachable")


@dataclass
class JobContext:
    """One attempt of one job, shared by the main thread and the heartbeat thread."""

    db: Database
    settings: Settings
    root: Path
    lease: jobqueue.Lease
    job: Job
    cancel: threading.Event = field(default_factory=threading.Event)
    lost: threading.Event = field(default_factory=threading.Event)
    stop: threading.Event = field(default_factory=threading.Event)

    def check(self) -> None:
        """A safe point: unwind here if the lease is lost, a cancel or a stop was asked."""
        if self.lost.is_set():
            raise jobqueue.LeaseLost(f"job {self.lease.job_id}: lease lost")
        if self.cancel.is_set():
            raise Cancelled()
        if self.stop.is_set():
            raise Stopping()

    def job_dir(self, *parts: str) -> Path:
        path = self.root.joinpath("jobs", str(self.job.id), *parts)
        path.mkdir(parents=True, exist_ok=True)
        return path


def check_quota(ctx: JobContext, incoming: int, what: str) -> None:
    """Refuse `incoming` new bytes that would take the registered files past the quota."""
    quota_mb = ctx.settings.data_quota_mb
    if quota_mb <= 0:
        return
    used = retry_while_busy(jobqueue.registered_bytes, ctx.db)
    if used + incoming > quota_mb * 2**20:
        raise DiskFull(
            f"data-dir quota of {quota_mb} MB (ROLAH_DATA_QUOTA_MB) reached: {used / 2**20:.1f} MB "
            f"registered, {what} needs {incoming / 2**20:.1f} MB more; "
            "the last committed checkpoint is intact"
        )


def register_artifacts(ctx: JobContext, out_dir: Path) -> int:
    """Register every regular file under out_dir (symlinks skipped) as an artifact."""
    files = [p for p in sorted(out_dir.rglob("*")) if p.is_file() and not p.is_symlink()]
    try:
        check_quota(ctx, sum(p.stat().st_size for p in files), f"{len(files)} artifact files")
    except DiskFull:
        shutil.rmtree(out_dir, ignore_errors=True)
        raise
    count = 0
    for path in files:
        kind = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        name, relative = path.relative_to(out_dir).as_posix(), str(path.relative_to(ctx.root))
        size, digest = path.stat().st_size, sha256_file(path)
        retry_while_busy(
            jobqueue.record_artifact, ctx.db, ctx.lease, name, relative, size, digest, kind
        )
        count += 1
    return count
