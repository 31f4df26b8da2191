"""The worker in process with the real RL core: train, resume, cancel, fail.

docs/promises.md, promises 2, 4, 6, 9, 11.
"""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import select

from server import jobqueue
from server.files import sha256_file
from server.models import Checkpoint, Job, JobStatus, Metric
from tests.helpers.api import TINY_TRAIN, fake_checkpoint
from worker.context import JobContext
from worker.jobs import remove_unregistered_checkpoints, save_checkpoint
from worker.rl.checkpoint import load_checkpoint
from worker.rl.config import TrainConfig
from worker.rl.trainer import HerdTrainer
from worker.runner import Runner


def _train_spec(**overrides):
    config = {**TINY_TRAIN, **overrides}
    config["hidden_sizes"] = tuple(config["hidden_sizes"])
    spec = TrainConfig(**config).validate().to_dict()
    spec.pop("num_procs")
    return spec


def _enqueue_train(db, **overrides) -> int:
    spec = _train_spec(**overrides)
    return jobqueue.enqueue(db, "train", spec, total_iterations=spec["iterations"])[0].id


def _job(db, job_id) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
    assert job is not None
    return job


def _metric_rows(db, job_id) -> list[tuple[int, int]]:
    with db.read() as s:
        rows = s.execute(
            select(Metric.iteration, Metric.attempt)
            .where(Metric.job_id == job_id)
            .order_by(Metric.iteration)
        ).all()
    return [(r[0], r[1]) for r in rows]


def _checkpoints(db, job_id) -> list[Checkpoint]:
    with db.read() as s:
        return list(
            s.scalars(
                select(Checkpoint).where(Checkpoint.job_id == job_id).order_by(Checkpoint.iteration)
            )
        )


def test_train_job_runs_to_success_with_metrics_and_checkpoints(db, settings):
    settings = settings.model_copy(update={"keep_checkpoints": 2})
    job_id = _enqueue_train(db)
    Runner(settings, "w1").run(once=True)
    job = _job(db, job_id)
    assert job.status == "succeeded", job.error
    assert job.result is not None and job.result["iterations"] == 4
    assert _metric_rows(db, job_id) == [(1, 1), (2, 1), (3, 1), (4, 1)]
    rows = _checkpoints(db, job_id)
    assert [c.iteration for c in rows] == [3, 4]  # last-K retention
    root = settings.ensure_data_dir()
    files = sorted(p.name for p in (root / "jobs" / str(job_id) / "checkpoints").iterdir())
    assert files == ["iter-0003-attempt-1.pt", "iter-0004-attempt-1.pt"]
    for c in rows:
        assert sha256_file(root / c.path) == c.sha256 and (root / c.path).stat().st_size == c.size
    assert load_checkpoint(root / rows[-1].path)["iteration"] == 4


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(2, 10)
def test_requeued_job_resumes_from_its_last_checkpoint(db, settings):
    """Attempt 1 dies after iteration 3's metric, before its checkpoint; attempt 2 resumes at 2."""
    job_id = _enqueue_train(db)
    claimed = jobqueue.claim(db, "ghost", 60.0)
    assert claimed is not None
    lease, job = claimed
    ctx = JobContext(db, settings, settings.ensure_data_dir(), lease, job)
    config = TrainConfig.from_dict({**job.spec, "num_procs": 1})
    with HerdTrainer(config) as trainer:
        for _ in range(3):
            m = trainer.run_iteration().to_dict()
            jobqueue.record_metric(db, lease, m["iteration"], m)
            if m["iteration"] == 2:
                save_checkpoint(ctx, trainer.save_checkpoint, 2)
    jobqueue.reap(db, now=time.time() + 120)  # the ghost's lease expires
    assert _job(db, job_id).status == "queued"
    Runner(settings, "w2").run(once=True)
    job = _job(db, job_id)
    assert job.status == "succeeded" and job.attempt == 2, job.error
    assert job.result is not None and job.result["resumed_from"] == 2
    assert _metric_rows(db, job_id) == [(1, 1), (2, 1), (3, 1), (4, 2)]
    latest = _checkpoints(db, job_id)[-1]
    assert latest.iteration == 4 and latest.attempt == 2


@pytest.mark.promise(11)
def test_a_registered_file_that_is_no_checkpoint_fails_the_job(db, settings):
    job_id = _enqueue_train(db)
    fake_checkpoint(db, settings, job_id, 2, b"not a torch archive")
    jobqueue.reap(db, now=time.time() + 120)
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "failed" and job.error


@pytest.mark.promise(11)
def test_sha_mismatch_fails_the_resume_with_a_clear_error(db, settings):
    job_id = _enqueue_train(db)
    fake_checkpoint(db, settings, job_id, 2, b"good bytes")
    root = settings.ensure_data_dir()
    (row,) = _checkpoints(db, job_id)
    (root / row.path).write_bytes(b"evil bytes")
    jobqueue.reap(db, now=time.time() + 120)
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "failed"
    assert "sha256" in (job.error or "") and "iteration 2" in (job.error or "")


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_evaluate_job_registers_its_outputs_as_artifacts(db, settings, client):
    train = client.post(
        "/api/v1/jobs", json={"kind": "train", "config": {**TINY_TRAIN, "iterations": 1}}
    ).json()
    Runner(settings, "w").run(once=True)
    (checkpoint,) = client.get(f"/api/v1/jobs/{train['id']}/checkpoints").json()
    tests = {
        "episodes": 1,
        "grid": "mass=0.5:1.5:2,friction=1:1:1",
        "noise": 0.0,
        "random_adversary": False,
        "horizon": 50,
    }
    r = client.post(
        "/api/v1/jobs", json={"kind": "evaluate", "checkpoint_id": checkpoint["id"], "tests": tests}
    )
    assert r.status_code == 201, r.text
    Runner(settings, "w").run(once=True)
    job = client.get(f"/api/v1/jobs/{r.json()['id']}").json()
    assert job["status"] == "succeeded", job["error"]
    assert job["result"] and job["attempt"] == 1
    artifacts = client.get(f"/api/v1/jobs/{job['id']}/artifacts").json()
    names = {a["name"] for a in artifacts}
    assert "results.json" in names
    (results,) = [a for a in artifacts if a["name"] == "results.json"]
    download = client.get(results["download_url"])
    assert download.status_code == 200 and download.json()


@pytest.mark.promise(14)
def test_a_full_disk_fails_the_job_with_the_reason(db, settings):
    settings = settings.model_copy(update={"min_free_mb": 10**12})
    job_id = _enqueue_train(db, iterations=1)
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "failed" and "MB free" in (job.error or "")
    assert _checkpoints(db, job_id) == []


@pytest.mark.promise(14)
def test_the_data_dir_quota_fails_the_job_and_keeps_what_is_stored(db, settings):
    settings = settings.model_copy(update={"data_quota_mb": 1})
    other = _enqueue_train(db, iterations=1)
    _, kept = fake_checkpoint(db, settings, other, 1, b"x" * (2**20 - 2048))  # quota nearly used
    job_id = _enqueue_train(db, iterations=2)
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "failed" and "quota of 1 MB" in (job.error or "")
    assert "ROLAH_DATA_QUOTA_MB" in (job.error or "") and job.attempt == 1
    assert _checkpoints(db, job_id) == []
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "checkpoints"
    assert list(folder.iterdir()) == []  # the refused file is removed, not left orphaned
    assert [c.id for c in _checkpoints(db, other)] == [kept]
    assert jobqueue.registered_bytes(db) == 2**20 - 2048


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(14)
def test_retention_keeps_a_long_run_under_the_quota(db, settings):
    settings = settings.model_copy(update={"data_quota_mb": 1, "keep_checkpoints": 1})
    job_id = _enqueue_train(db, iterations=16)
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "succeeded", job.error
    rows = _checkpoints(db, job_id)
    assert [c.iteration for c in rows] == [16]  # the final checkpoint is the one kept
    assert 16 * rows[0].size > 2**20  # all 16 would not fit: retention keeps it under
    assert jobqueue.registered_bytes(db) <= 2**20


@pytest.mark.promise(9, 14)
def test_a_new_attempt_removes_what_a_killed_one_left(db, settings):
    """A torn temp file and a renamed-but-uncommitted file are removed; the registered
    checkpoint the job resumes from is kept."""
    job_id = _enqueue_train(db, iterations=3)
    lease, kept = fake_checkpoint(db, settings, job_id, 1, b"registered")
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "checkpoints"
    (folder / ".tmp-abc.pt").write_bytes(b"torn")
    (folder / "iter-0002-attempt-1.pt").write_bytes(b"renamed, row never committed")
    jobqueue.reap(db, now=time.time() + 120)
    claimed = jobqueue.claim(db, "w", 60.0)
    assert claimed is not None
    ctx = JobContext(db, settings, settings.ensure_data_dir(), claimed[0], claimed[1])
    removed = remove_unregistered_checkpoints(ctx)
    assert sorted(removed) == [".tmp-abc.pt", "iter-0002-attempt-1.pt"]
    assert [p.name for p in folder.iterdir()] == ["iter-0001-attempt-1.pt"]
    assert [c.id for c in _checkpoints(db, job_id)] == [kept]


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(2)
def test_an_idle_worker_reaps_a_lost_workers_job_without_the_api(db, settings):
    job_id = _enqueue_train(db, iterations=1)
    assert jobqueue.claim(db, "lost", 0.01) is not None  # a worker that dies at once
    time.sleep(0.05)
    Runner(settings, "w").run(once=True)  # no API process, so no reaper but the worker's
    job = _job(db, job_id)
    assert job.status == "succeeded", job.error
    assert (job.attempt, job.crash_count, job.worker_id) == (2, 1, "w")


@pytest.mark.promise(5)
def test_a_bad_spec_fails_without_retry(db, settings):
    job_id = jobqueue.enqueue(db, "train", {**_train_spec(), "worst_k": 5})[0].id
    Runner(settings, "w").run(once=True)
    job = _job(db, job_id)
    assert job.status == "failed" and "worst_k" in (job.error or "")
    assert job.attempt == 1


@pytest.mark.promise(6)
def test_cancel_of_a_running_job_is_seen_within_an_iteration(db, settings):
    settings = settings.model_copy(update={"lease_s": 0.9})
    job_id = _enqueue_train(db, iterations=200, checkpoint_interval=50)
    runner = Runner(settings, "w")
    thread = threading.Thread(target=runner.run, kwargs={"once": True})
    thread.start()
    try:
        deadline = time.time() + 60
        while not _metric_rows(db, job_id) and time.time() < deadline:
            time.sleep(0.1)
        jobqueue.request_cancel(db, job_id)
        cancelled_at = time.time()
        thread.join(timeout=30)
    finally:
        runner.stopping.set()
        thread.join()
    job = _job(db, job_id)
    assert job.status == "cancelled" and job.attempt == 1
    assert time.time() - cancelled_at < 10
    assert len(_metric_rows(db, job_id)) < 20
    assert jobqueue.claim(db, "w2", 10.0) is None  # never retried


@pytest.mark.promise(5)
def test_stop_gives_the_job_back_without_counting_a_crash(db, settings):
    job_id = _enqueue_train(db, iterations=200, checkpoint_interval=50)
    runner = Runner(settings, "w")
    thread = threading.Thread(target=runner.run, kwargs={"once": True})
    thread.start()
    deadline = time.time() + 60
    while not _metric_rows(db, job_id) and time.time() < deadline:
        time.sleep(0.1)
    runner.stopping.set()
    assert runner.current is not None
    runner.current.stop.set()
    thread.join(timeout=30)
    job = _job(db, job_id)
    assert (job.status, job.crash_count) == (JobStatus.queued, 0)


def test_worker_settings_flags_errors_name_the_flag(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from worker.runner import main

    assert main(["--bogus"]) == 2
    assert "--bogus" in capsys.readouterr().err
    assert main(["--lease-seconds", "abc"]) == 2
    assert "--lease-seconds" in capsys.readouterr().err
    assert main(["--lease-seconds", "0"]) == 2
    assert "--lease-seconds" in capsys.readouterr().err
    assert main(["--max-jobs", "0"]) == 2
    assert "--max-jobs" in capsys.readouterr().err


def test_serve_flags_errors_name_the_flag(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from server.serve import main

    assert main(["--workers", "-1"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert main(["--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    assert main(["--nope"]) == 2
    assert "--nope" in capsys.readouterr().err
    assert main(["--reaper-interval", "-1"]) == 2
    assert "--reaper-interval" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.promise(8)
@pytest.mark.sqlite_only  # on PostgreSQL: test_postgres.py's frozen-transaction tests
def test_worker_writes_outlast_a_lock_held_past_the_busy_timeout(tmp_path):
    import sqlite3

    from server.db import Database, upgrade
    from worker.context import retry_while_busy

    db = Database(f"sqlite:///{tmp_path / 'x.db'}", busy_timeout_ms=100)
    upgrade(db)
    holder = sqlite3.connect(tmp_path / "x.db", isolation_level=None, check_same_thread=False)
    holder.execute("BEGIN EXCLUSIVE")
    release = threading.Timer(1.0, lambda: holder.execute("ROLLBACK"))
    release.start()
    try:
        job, created = retry_while_busy(jobqueue.enqueue, db, "train", {"a": 1})
    finally:
        release.join()
        holder.close()
    assert created and job.id == 1
    db.dispose()


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_a_job_uses_its_workers_share_of_the_cores(db, settings):
    """ROLAH_WORKER_CORES (rolah serve: cores / workers) sizes the job's rollout engine."""
    job_id = _enqueue_train(db, iterations=1)
    Runner(settings.model_copy(update={"worker_cores": 2}), "w1").run(once=True)
    job = _job(db, job_id)
    assert job.status == "succeeded", job.error
    assert job.result is not None and job.result["num_procs"] == 2
    one = _enqueue_train(db, iterations=1)
    Runner(settings, "w1").run(once=True)  # the fixture's worker_cores=1
    result = _job(db, one).result
    assert result is not None and result["num_procs"] == 1


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_database_away_past_the_retries_gives_the_job_back_not_failed(db, settings, monkeypatch):
    """A transient database error reaching the runner (an outage longer than the retries)
    is not the job's fault: the job goes back to the queue uncounted, never `failed`."""
    import sqlite3

    from sqlalchemy.exc import OperationalError

    import worker.runner as runner_module

    job_id = _enqueue_train(db)

    def database_away(ctx):
        raise OperationalError(
            "UPDATE jobs ...", {}, sqlite3.OperationalError("database is locked")
        )

    monkeypatch.setattr(runner_module, "run_job", database_away)
    Runner(settings, "w1").run(max_jobs=1)
    job = _job(db, job_id)
    assert (job.status, job.crash_count, job.error) == ("queued", 0, None)
    monkeypatch.undo()
    Runner(settings, "w2").run(once=True)  # the database back: the job runs
    assert _job(db, job_id).status == "succeeded"
