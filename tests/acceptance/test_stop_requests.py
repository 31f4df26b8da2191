"""A stop or a cancel landing while a job is inside a C extension's initialisation: a real
`rolah worker` process paused there by its test hook (ROLAH_TEST_PAUSE_AT, worker/test_pause.py)
while an evaluation writes its plots (matplotlib.ft2font, imported by write_outputs).

A stop is a request the job honours at its next safe point, or the worker gives the job
back and exits once the stop grace has passed; either way the job is queued again with no
crash counted and a new worker runs it to success. A cancel there ends the job cancelled.
Nothing is thrown into the import: it would come out as the extension's ImportError, a
failure of the job, and break the interpreter at exit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from server import jobqueue
from server.db import Database, upgrade
from server.models import Artifact, Job, JobStatus
from server.schemas import EvaluateJobCreate
from server.settings import Settings
from server.specs import evaluate_spec
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import wait_for
from worker.rl.config import TrainConfig
from worker.runner import Runner

PAUSED_IMPORT = "matplotlib.ft2font"
GRID_TESTS = {
    "episodes": 1,
    "grid": "mass=0.5:1.5:2,friction=1:1:1",
    "noise": 0.0,
    "random_adversary": False,
    "horizon": 50,
}
"""An evaluation of seconds whose results include plots (heatmap.png: matplotlib)."""


@dataclass
class Setup:
    tmp: Path
    data: Path
    db: Database
    database_url: str | None
    job_id: int

    def job(self) -> Job:
        with self.db.read() as s:
            job = s.get(Job, self.job_id)
        assert job is not None
        return job

    def artifacts(self) -> set[str]:
        with self.db.read() as s:
            rows = s.query(Artifact).filter(Artifact.job_id == self.job_id).all()
        return {r.name for r in rows}


@pytest.fixture
def setup(tmp_path: Path, database_url: str | None) -> Iterator[Setup]:
    """A trained checkpoint (an in-process worker) and a queued evaluation of it."""
    data = tmp_path / "data"
    settings = Settings(data_dir=data, database_url=database_url, live_view=False)
    db = Database(settings.resolved_database_url)
    upgrade(db)
    config = {**TINY_TRAIN, "iterations": 1, "hidden_sizes": tuple(TINY_TRAIN["hidden_sizes"])}
    spec = TrainConfig(**config).to_dict()
    spec.pop("num_procs")
    train = jobqueue.enqueue(db, "train", spec)[0].id
    Runner(settings, "setup").run(once=True)
    row = jobqueue.latest_checkpoint_row(db, train)
    assert row is not None
    body = {"kind": "evaluate", "checkpoint_id": row.id, "tests": GRID_TESTS}
    payload = EvaluateJobCreate.model_validate(body)
    job_id = jobqueue.enqueue(db, "evaluate", evaluate_spec(db, payload, data))[0].id
    try:
        yield Setup(tmp_path, data, db, database_url, job_id)
    finally:
        db.dispose()


def _worker(setup: Setup, log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    base |= {"ROLAH_DATABASE_URL": setup.database_url} if setup.database_url else {}
    base |= {"ROLAH_LIVE_VIEW": "false", **(env or {})}
    cmd = [sys.executable, "-m", "worker.runner", "--data-dir", str(setup.data), "--once"]
    cmd += ["--lease-seconds", "3", "--poll-interval", "0.2"]
    with open(log, "wb") as out:
        return subprocess.Popen(cmd, env=base, stdout=out, stderr=subprocess.STDOUT)


def _paused_worker(setup: Setup, env: dict[str, str]) -> tuple[subprocess.Popen[bytes], Path]:
    """A worker that claims the evaluation and pauses inside matplotlib.ft2font's init."""
    marker = setup.tmp / "paused"
    hook = {"ROLAH_TEST_PAUSE_AT": PAUSED_IMPORT, "ROLAH_TEST_PAUSE_FILE": str(marker)}
    proc = _worker(setup, setup.tmp / "worker.log", {**hook, **env})
    wait_for(marker.exists, 180, f"the worker paused inside {PAUSED_IMPORT}'s initialisation")
    assert setup.job().status == JobStatus.running
    return proc, marker


def _stop(proc: subprocess.Popen[bytes], log: Path) -> None:
    """SIGTERM, and wait until the worker has taken the stop in."""
    proc.send_signal(signal.SIGTERM)
    wait_for(lambda: "signal 15, stopping" in log.read_text(), 60, "the worker to see the stop")


def _exited_cleanly(setup: Setup, proc: subprocess.Popen[bytes], log: Path) -> None:
    """Exit status 0, the job never failed, no fatal error at the interpreter's exit."""
    assert proc.wait(timeout=120) == 0, log.read_text()
    text = log.read_text()
    assert "Fatal Python error" not in text, text
    assert "ImportError" not in text, text
    for failure in (f"job {setup.job_id} failed", f"job {setup.job_id}: failed"):
        assert failure not in text, text


def _runs_to_success(setup: Setup) -> None:
    """A new worker (no pause) claims the job again and finishes it."""
    proc = _worker(setup, setup.tmp / "worker-2.log")
    try:
        assert proc.wait(timeout=300) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    job = setup.job()
    assert (job.status, job.attempt, job.crash_count) == (JobStatus.succeeded, 2, 0), job.error
    assert {"results.json", "heatmap.png"} <= setup.artifacts()


def _end(proc: subprocess.Popen[bytes], marker: Path) -> None:
    marker.unlink(missing_ok=True)
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _given_back_then_succeeds(setup: Setup) -> None:
    """The job is back in the queue, no crash counted, and another worker finishes it."""
    job = setup.job()
    assert (job.status, job.attempt, job.crash_count) == (JobStatus.queued, 1, 0), job.error
    _runs_to_success(setup)


@pytest.mark.slow  # about 25 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 5)
def test_a_stop_inside_a_c_extensions_import_is_honoured_at_the_next_safe_point(
    setup: Setup,
) -> None:
    proc, marker = _paused_worker(setup, {"ROLAH_STOP_GRACE_S": "600"})
    log = setup.tmp / "worker.log"
    try:
        _stop(proc, log)
        marker.unlink()  # the import goes on, the plots are written, then the job unwinds
        _exited_cleanly(setup, proc, log)
        assert f"job {setup.job_id}: back to the queue (worker stopping)" in log.read_text()
    finally:
        _end(proc, marker)
    _given_back_then_succeeds(setup)


@pytest.mark.slow  # about 25 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 5)
def test_a_job_that_reaches_no_safe_point_is_given_back_after_the_stop_grace(
    setup: Setup,
) -> None:
    proc, marker = _paused_worker(setup, {"ROLAH_STOP_GRACE_S": "2"})
    log = setup.tmp / "worker.log"
    try:
        _stop(proc, log)  # the import stays paused: the worker gives up waiting
        _exited_cleanly(setup, proc, log)
        assert f"job {setup.job_id} reached no safe point 2 s after the stop" in log.read_text()
    finally:
        _end(proc, marker)
    _given_back_then_succeeds(setup)


@pytest.mark.slow  # about 15 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(6)
def test_a_cancel_inside_a_c_extensions_import_ends_the_job_cancelled(setup: Setup) -> None:
    proc, marker = _paused_worker(setup, {"ROLAH_CANCEL_GRACE_S": "2"})
    log = setup.tmp / "worker.log"
    try:
        jobqueue.request_cancel(setup.db, setup.job_id)
        wait_for(lambda: setup.job().status == JobStatus.cancelled, 60, "the forced cancel")
        _exited_cleanly(setup, proc, log)
    finally:
        _end(proc, marker)
    job = setup.job()
    assert (job.attempt, job.crash_count) == (1, 0)
    assert jobqueue.claim(setup.db, "other", 3.0) is None  # never retried
