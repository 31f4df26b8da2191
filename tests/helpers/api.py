"""The in-process API's test constants and helpers: token, hosts, a tiny train spec, checkpoints."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient

from server import jobqueue
from server.db import Database
from server.files import sha256_file
from server.settings import Settings
from tests.helpers.configs import TINY_TRAIN

TOKEN = "test-token-0123456789"


TEST_HOSTS = [*Settings.model_fields["allowed_hosts"].default, "testserver"]


"""The production Host allowlist plus the Host that FastAPI's TestClient sends."""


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
