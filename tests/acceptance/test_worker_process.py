"""A real `rolah worker` process on its own data dir: a job that ignores its cancel flag.

The iteration below takes far longer than the cancel grace and checks no flag inside:
at the grace the worker must end the job cancelled, never retried, and exit
(docs/promises.md, promise 6).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server import jobqueue
from server.db import Database, upgrade
from server.models import Job
from tests.helpers.api import TINY_TRAIN
from tests.helpers.service import wait_for
from worker.rl.config import TrainConfig


def _job(db: Database, job_id: int) -> Job:
    with db.read() as s:
        job = s.get(Job, job_id)
    assert job is not None
    return job


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(6)
def test_a_cancel_the_iteration_ignores_is_forced_within_the_grace(
    tmp_path: Path, database_url: str | None
) -> None:
    data = tmp_path / "data"
    db = Database(database_url or f"sqlite:///{data / 'rolah.db'}")
    upgrade(db)
    config = {**TINY_TRAIN, "batch_size": 200_000, "adversary_batch_size": 100_000}
    config["hidden_sizes"] = tuple(config["hidden_sizes"])
    spec = TrainConfig(**config).to_dict()
    spec.pop("num_procs")
    job_id = jobqueue.enqueue(db, "train", spec)[0].id
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"ROLAH_DATABASE_URL": database_url} if database_url else {}
    # no live view: its start (a viser child) takes seconds under load; the test's cancel
    # must land in the iteration
    env |= {"ROLAH_LIVE_VIEW": "false"}
    cmd = [
        sys.executable,
        "-m",
        "worker.runner",
        "--data-dir",
        str(data),
        "--once",
        "--lease-seconds",
        "3",
        "--cancel-grace",
        "4",
        "--poll-interval",
        "0.2",
    ]
    with open(tmp_path / "worker.log", "wb") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: _job(db, job_id).status == "running", 60, "the claim")
        time.sleep(6)  # past the setup (imports, the trainer) even under load: inside the
        # first iteration, which takes far longer (300,000 env steps)
        jobqueue.request_cancel(db, job_id)
        asked = time.monotonic()
        wait_for(lambda: _job(db, job_id).status == "cancelled", 20, "the forced cancel")
        assert time.monotonic() - asked < 4 + 3  # the grace, plus a heartbeat and slack
        assert proc.wait(timeout=30) == 0  # the worker exits once it has marked the job
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    job = _job(db, job_id)
    assert job.attempt == 1 and job.iteration == 0
    assert jobqueue.claim(db, "other", 3.0) is None
    db.dispose()
