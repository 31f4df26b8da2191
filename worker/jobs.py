"""Running one claimed job: training through HerdTrainer, evaluation through evaluate_checkpoint.

Every effect goes through the fenced queue functions with the job's lease;
`JobContext.check()` (worker.context) raises `Cancelled` or `Stopping` between
iterations. Checkpoints land in DATA_DIR/jobs/<id>/checkpoints/ (file names
carry the attempt, so a fenced-out worker can only clobber its own files); a
row is committed only after the file is complete (docs/promises.md, promise 9).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import worker.live  # noqa: F401  (MUJOCO_GL=egl by default, before MuJoCo loads)
from server import jobqueue
from server.files import FileMismatch, UnsafePath, sha256_file, verified_file
from server.models import Checkpoint, JobKind
from server.policy_store import load_stored as load_stored_policy
from worker.context import DiskFull, JobContext, check_quota, register_artifacts, retry_while_busy
from worker.rl.cores import usable_cores
from worker.rl.jsonsafe import json_safe

log = logging.getLogger("rolah.worker")


def run_job(ctx: JobContext) -> dict[str, Any]:
    """Run the job to its end; returns its result. Raises Cancelled, Stopping, LeaseLost."""
    if ctx.job.kind == JobKind.train:
        return run_train(ctx)
    if ctx.job.kind == JobKind.evaluate:
        return run_evaluate(ctx)
    raise ValueError(f"unknown job kind {ctx.job.kind!r}")


# --- training ---------------------------------------------------------------------------


def job_cores(ctx: JobContext) -> int:
    """The cores this worker's job may use (ROLAH_WORKER_CORES; 0: all this process may)."""
    return ctx.settings.worker_cores or usable_cores()


def run_train(ctx: JobContext) -> dict[str, Any]:
    from worker.rl.config import TrainConfig

    cores = job_cores(ctx)
    config = TrainConfig.from_dict({**ctx.job.spec, "num_procs": cores}).validate()
    remove_unregistered_checkpoints(ctx)
    latest = jobqueue.latest_checkpoint_row(ctx.db, ctx.job.id)
    path = None if latest is None else _verified_checkpoint(ctx, latest)
    from worker.rl.trainer import HerdTrainer

    if path is None:
        trainer = HerdTrainer(config)
    else:
        trainer = HerdTrainer.from_checkpoint(str(path), num_procs=cores)
    from worker.live.job import live_view, save_artifacts
    from worker.metric_files import job_sinks, register_metric_files

    last: dict[str, Any] = {}
    with trainer, live_view(ctx, trainer) as live, job_sinks(ctx, trainer.iteration) as sinks:
        resumed_from = trainer.iteration
        while trainer.iteration < config.iterations:
            ctx.check()  # the safe point of a stop or a cancel: between iterations
            metrics = trainer.run_iteration()
            last = json_safe(metrics.to_dict())
            iteration = int(last["iteration"])
            retry_while_busy(jobqueue.record_metric, ctx.db, ctx.lease, iteration, last)
            sinks.write(last)  # DATA_DIR/jobs/<id>/metrics/ (worker/metric_files.py)
            live.on_iteration(last, trainer)
            if iteration % config.checkpoint_interval == 0 or iteration >= config.iterations:
                save_checkpoint(ctx, trainer.save_checkpoint, iteration)
        save_artifacts(ctx, live, trainer)
    register_metric_files(ctx)
    return {
        "iterations": trainer.iteration,
        "resumed_from": resumed_from,
        "num_procs": trainer.engine.num_procs,
        "last_metrics": last,
    }


def remove_unregistered_checkpoints(ctx: JobContext) -> list[str]:
    """Files a killed attempt left in the job's checkpoint folder: temp files of a torn save
    and files renamed but never committed. Never served; removed so retention bounds disk."""
    folder = ctx.job_dir("checkpoints")
    registered = retry_while_busy(jobqueue.checkpoint_paths, ctx.db, ctx.job.id)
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
    row, replaced = retry_while_busy(
        jobqueue.record_checkpoint, ctx.db, ctx.lease, iteration, relative, size, digest
    )
    stale = retry_while_busy(
        jobqueue.prune_checkpoints, ctx.db, ctx.lease, ctx.settings.keep_checkpoints
    )
    for old in [p for p in [replaced, *stale] if p]:
        with contextlib.suppress(FileNotFoundError):
            os.remove(ctx.root / old)
    return row


# --- evaluation -------------------------------------------------------------------------


def run_evaluate(ctx: JobContext) -> dict[str, Any]:
    from worker.rl.evaluation import evaluate_checkpoint, evaluate_policy

    spec = ctx.job.spec
    policy, path = None, None  # or an outside policy (POST /policies), checked by its sha256
    if spec.get("policy_id") is not None:
        path, policy = load_stored_policy(ctx.root, str(spec["policy_id"]))
    else:
        path = _agent_checkpoint(ctx, spec, "checkpoint_id", "checkpoint_of_job")
    if path is None:
        raise RuntimeError("the evaluate spec names no agent (checkpoint_id)")
    tests = {**spec["tests"], "num_procs": job_cores(ctx)}
    cross = _agent_checkpoint(ctx, spec, "cross_herd_checkpoint_id", "cross_herd_of_job")
    if cross is not None:
        tests["cross_herd"] = str(cross)
    out_dir = ctx.job_dir("artifacts", f"attempt-{ctx.lease.attempt}")

    def progress(*_args: Any, **_kwargs: Any) -> None:
        ctx.check()  # the safe points: between the evaluation's stages

    if policy is None:
        result = evaluate_checkpoint(str(path), tests, str(out_dir), progress)
    else:
        result = evaluate_policy(policy, str(path), tests, str(out_dir), progress)
    ctx.check()  # and after the files are written, before they are registered
    register_artifacts(ctx, out_dir)
    return dict(json_safe(result))


def _agent_checkpoint(
    ctx: JobContext, spec: dict[str, Any], by_id: str, of_job: str
) -> Path | None:
    """The checkpoint a spec names: a checkpoint row's id, or (a study's steps) the final
    checkpoint of a train job, which succeeded before this job was claimed; with
    `checkpoint_iteration` (a herd-gap point), the agent's checkpoint of that iteration."""
    if spec.get(by_id) is not None:
        return _checkpoint_by_id(ctx, int(spec[by_id]))
    if spec.get(of_job) is None:
        return None
    job, at = int(spec[of_job]), spec.get("checkpoint_iteration")
    if of_job == "checkpoint_of_job" and at is not None:
        row = jobqueue.checkpoint_row_at(ctx.db, job, int(at))
        if row is None:
            raise RuntimeError(f"job {job} has no checkpoint of iteration {at}")
        return _verified_checkpoint(ctx, row)
    row = jobqueue.latest_checkpoint_row(ctx.db, job)
    if row is None:
        raise RuntimeError(f"job {job} has no checkpoint ({of_job})")
    return _verified_checkpoint(ctx, row)


def _checkpoint_by_id(ctx: JobContext, checkpoint_id: int) -> Path:
    with ctx.db.read() as s:
        row = s.get(Checkpoint, checkpoint_id)
    if row is None:
        raise RuntimeError(f"checkpoint {checkpoint_id} no longer exists")
    return _verified_checkpoint(ctx, row)
