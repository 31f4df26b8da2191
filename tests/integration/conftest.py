"""Fixtures: a real SQLite file in a temp dir, the app in process, queue helpers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server import jobqueue
from server.app import create_app
from server.db import Database, upgrade
from server.files import sha256_file
from server.settings import Settings

TOKEN = "test-token-0123456789"
TEST_HOSTS = [*Settings.model_fields["allowed_hosts"].default, "testserver"]
"""The production Host allowlist plus the Host that FastAPI's TestClient sends."""

TINY_TRAIN: dict[str, Any] = {
    "env_id": "Hopper-v5",
    "method": "rolah",
    "herd_size": 2,
    "worst_k": 1,
    "iterations": 4,
    "batch_size": 200,
    "adversary_batch_size": 100,
    "envs_per_adversary": 2,
    "horizon": 100,
    "hidden_sizes": [16, 16],
    "checkpoint_interval": 1,
}


@pytest.fixture(autouse=True)
def allow_testclient_host(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every app a test here builds answers TestClient's Host, as ROLAH_ALLOWED_HOSTS would."""
    monkeypatch.setenv("ROLAH_ALLOWED_HOSTS", json.dumps(TEST_HOSTS))


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        token=TOKEN,
        allowed_hosts=TEST_HOSTS,
        lease_s=3.0,
        reaper_interval_s=1.0,
        max_queued_jobs=20,
        max_body_bytes=100_000,
        poll_interval_s=0.2,
        cancel_grace_s=20.0,
    )


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database(settings.resolved_database_url, settings.busy_timeout_ms)
    upgrade(database)
    yield database
    database.dispose()


@pytest.fixture
def client(settings: Settings, db: Database) -> Iterator[TestClient]:
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        yield c


def submit_train(client: TestClient, **overrides: Any) -> dict[str, Any]:
    r = client.post("/api/v1/jobs", json={"kind": "train", "config": {**TINY_TRAIN, **overrides}})
    assert r.status_code == 201, r.text
    job: dict[str, Any] = r.json()
    return job


def fake_checkpoint(
    db: Database, settings: Settings, job_id: int, iteration: int, content: bytes = b"ckpt"
) -> tuple[jobqueue.Lease, int]:
    """Claim `job_id` (must be the oldest queued) and register a file as its checkpoint."""
    claimed = jobqueue.claim(db, "test-worker", 60.0)
    assert claimed is not None and claimed[0].job_id == job_id
    lease = claimed[0]
    root = settings.ensure_data_dir()
    folder = root / "jobs" / str(job_id) / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"iter-{iteration:04d}-attempt-{lease.attempt}.pt"
    path.write_bytes(content)
    row, _ = jobqueue.record_checkpoint(
        db, lease, iteration, str(path.relative_to(root)), len(content), sha256_file(path)
    )
    return lease, row.id
