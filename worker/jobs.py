"""Running one claimed job: training through HerdTrainer, evaluation through evaluate_checkpoint.

Every effect goes through the fenced queue functions with the job's lease;
`JobContext.check()` raises `Cancelled` or `Stopping` between iterations.
Checkpoints land in DATA_DIR/jobs/<id>/checkpoints/ (file names carry the
attempt, so a fenced-out worker can only clobber its own files); a row is
committed only after the file is complete (PROMISES.md 9).
"""

from __future__ import annotations

import contextlib
import logging
import math
import mimetypes
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

from sqlalchemy.exc import OperationalError

import worker.live  # noqa: F401  (MUJOCO_GL=egl by default, before MuJoCo loads)
from server import queue
from server.db import Database
from server.files import FileMismatch, UnsafePath, sha256_file, verified_file
from server.models import Checkpoint, Job
from server.settings import Settings

T = TypeVar("T")
P = ParamSpec("P")
RETRIES = 5

log = logging.getLogger("rolah.worker")


class Cancelled(Exception):
    """The job's cancel flag was seen."""


class Stopping(Exception):
    """The worker was asked to stop (SIGTERM/SIGINT); the job goes back to the queue."""


class DiskFull(RuntimeError):
    """Too little free disk to write a checkpoint safely, or the data-dir quota is reached."""


def check_quota(ctx: JobContext, incoming: int, what: str) -> None:
    """Refuse `incoming` new bytes that would take the registered files past the quota."""
    quota_mb = ctx.settings.data_quota_mb
    if quota_mb <= 0:
        return
    used = durable(queue.registered_bytes, ctx.db)
    if used + incoming > quota_mb * 2**20:
        raise DiskFull(
            f"data-dir quota of {quota_mb} MB (ROLAH_DATA_QUOTA_MB) reached: {used / 2**20:.1f} MB "
            f"registered, {what} needs {incoming / 2**20:.1f} MB more; "
            "the last committed checkpoint is intact"
        )


@dataclass
class JobContext:
    """One attempt of one job, shared by the main thread and the heartbeat thread."""

    db: Database
    settings: Settings
    root: Path
    lease: queue.Lease
    job: Job
    cancel: threading.Event = field(default_factory=threading.Event)
    lost: threading.Event = field(default_factory=threading.Event)
    stop: threading.Event = field(default_factory=threading.Event)
    interruptible: bool = False

    def check(self) -> None:
        if self.lost.is_set():
            raise queue.LeaseLost(f"job {self.lease.job_id}: lease lost")
        if self.cancel.is_set():
            raise Cancelled()
        if self.stop.is_set():
            raise Stopping()

    @contextlib.contextmanager
    def interrupt_window(self) -> Iterator[None]:
        """Mark a stretch (an iteration, an evaluation) that a signal may abort."""
        self.interruptible = True
        try:
            yield
        finally:
            self.interruptible = False

    def job_dir(self, *parts: str) -> Path:
        path = self.root.joinpath("jobs", str(self.job.id), *parts)
        path.mkdir(parents=True, exist_ok=True)
        return path


def durable(call: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """Run a queue write, retrying while the database stays busy past busy_timeout."""
    for attempt in range(RETRIES):
        try:
            return call(*args, **kwargs)
        except OperationalError as e:
            busy = "locked" in str(e).lower() or "busy" in str(e).lower()
            if not busy or attempt == RETRIES - 1:
                raise
            time.sleep(0.5 * 2**attempt)
    raise AssertionError("unreachable")


def finite(value: Any) -> Any:
    """JSON-safe copy: NaN and infinities become None (the API emits strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return finite(value.item())
    return value


def run_job(ctx: JobContext) -> dict[str, Any]:
    """Run the job to its end; returns its result. Raises Cancelled, Stopping, LeaseLost."""
    if ctx.job.kind == "train":
        return run_train(ctx)
    if ctx.job.kind == "evaluate":
        return run_evaluate(ctx)
    raise ValueError(f"unknown job kind {ctx.job.kind!r}")


# --- training ---------------------------------------------------------------------------


def run_train(ctx: JobContext) -> dict[str, Any]:
    from worker.rl.config import TrainConfig

    config = TrainConfig.from_dict({**ctx.job.spec, "num_procs": 1}).validate()
    remove_unregistered_checkpoints(ctx)
    latest = queue.latest_checkpoint(ctx.db, ctx.job.id)
    path = None if latest is None else _verified_checkpoint(ctx, latest)
    with ctx.interrupt_window():  # importing torch and building the herd take seconds
        from worker.rl.trainer import HerdTrainer

        if path is None:
            trainer = HerdTrainer(config)
        else:
            trainer = HerdTrainer.from_checkpoint(str(path), num_procs=1)
    from worker.live.job import live_view, save_artifacts

    last: dict[str, Any] = {}
    with trainer, live_view(ctx, trainer) as live:
        resumed_from = trainer.iteration
        while trainer.iteration < config.iterations:
            ctx.check()
            with ctx.interrupt_window():
                metrics = trainer.run_iteration()
            last = finite(metrics.to_dict())
            iteration = int(last["iteration"])
            durable(queue.record_metric, ctx.db, ctx.lease, iteration, last)
            live.on_iteration(last, trainer)
            if iteration % config.checkpoint_interval == 0 or iteration >= config.iterations:
                save_checkpoint(ctx, trainer.save_checkpoint, iteration)
        save_artifacts(ctx, live, trainer)
    return {"iterations": trainer.iteration, "resumed_from": resumed_from, "last_metrics": last}


def remove_unregistered_checkpoints(ctx: JobContext) -> list[str]:
    """Files a killed attempt left in the job's checkpoint folder: temp files of a torn save
    and files renamed but never committed. Never served; removed so retention bounds disk."""
    folder = ctx.job_dir("checkpoints")
    registered = durable(queue.checkpoint_paths, ctx.db, ctx.job.id)
    removed = []
    for path in folder.iterdir():
        if path.is_file() and str(path.relative_to(ctx.root)) not in registered:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            removed.append(path.name)
    if removed:
        log.info("job %s: removed %d unregistered checkpoint files", ctx.job.id, len(removed))
    return removed


def _verified_checkpoint(ctx: JobContext, row: Checkpoint) -> Path:
    """The checkpoint file, checked against its row's sha256 before anything loads it."""
    try:
        return verified_file(ctx.root, row.path, row.size, row.sha256)
    except (UnsafePath, FileMismatch) as e:
        raise RuntimeError(f"checkpoint {row.id} (iteration {row.iteration}): {e}") from e


def save_checkpoint(ctx: JobContext, save: Callable[[str], None], iteration: int) -> Checkpoint:
    """Save atomically (the trainer's job), hash it, then commit its row; prune old ones."""
    folder = ctx.job_dir("checkpoints")
    free_mb = shutil.disk_usage(folder).free // 2**20
    if free_mb < ctx.settings.min_free_mb:
        raise DiskFull(
            f"only {free_mb} MB free in {folder}; checkpoints need {ctx.settings.min_free_mb} MB "
            "(ROLAH_MIN_FREE_MB); the last committed checkpoint is intact"
        )
    path = folder / f"iter-{iteration:04d}-attempt-{ctx.lease.attempt}.pt"
    save(str(path))
    try:  # pruning comes after the commit, so the new file counts on top of the old ones
        check_quota(ctx, path.stat().st_size, f"the checkpoint of iteration {iteration}")
    except DiskFull:
        os.remove(path)
        raise
    relative = str(path.relative_to(ctx.root))
    size, digest = path.stat().st_size, sha256_file(path)
    row, replaced = durable(
        queue.record_checkpoint, ctx.db, ctx.lease, iteration, relative, size, digest
    )
    stale = durable(queue.prune_checkpoints, ctx.db, ctx.lease, ctx.settings.keep_checkpoints)
    for old in [p for p in [replaced, *stale] if p]:
        with contextlib.suppress(FileNotFoundError):
            os.remove(ctx.root / old)
    return row


# --- evaluation -------------------------------------------------------------------------


def run_evaluate(ctx: JobContext) -> dict[str, Any]:
    from worker.rl.evaluation import evaluate_checkpoint

    spec = ctx.job.spec
    path = _checkpoint_by_id(ctx, int(spec["checkpoint_id"]))
    tests = {**spec["tests"], "num_procs": 1}
    if spec.get("cross_herd_checkpoint_id") is not None:
        tests["cross_herd"] = str(_checkpoint_by_id(ctx, int(spec["cross_herd_checkpoint_id"])))
    out_dir = ctx.job_dir("artifacts", f"attempt-{ctx.lease.attempt}")

    def progress(*_args: Any, **_kwargs: Any) -> None:
        ctx.check()

    with ctx.interrupt_window():
        result = evaluate_checkpoint(str(path), tests, str(out_dir), progress)
    register_artifacts(ctx, out_dir)
    return dict(finite(result))


def _checkpoint_by_id(ctx: JobContext, checkpoint_id: int) -> Path:
    with ctx.db.read() as s:
        row = s.get(Checkpoint, checkpoint_id)
    if row is None:
        raise RuntimeError(f"checkpoint {checkpoint_id} no longer exists")
    return _verified_checkpoint(ctx, row)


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
        durable(queue.record_artifact, ctx.db, ctx.lease, name, relative, size, digest, kind)
        count += 1
    return count
