"""Checkpoint and artifact downloads: by id only, inside the data dir, no symlinks.

docs/promises.md, promise 13.
"""

from __future__ import annotations

import hashlib
import os

import pytest
from sqlalchemy import update

from server import jobqueue
from server.files import sha256_file
from server.models import Checkpoint
from tests.helpers.api import fake_checkpoint, submit_train

JOBS = "/api/v1/jobs"


@pytest.fixture
def job_with_checkpoints(client, db, settings):
    job = submit_train(client)
    lease, first = fake_checkpoint(db, settings, job["id"], 1, b"one")
    root = settings.ensure_data_dir()
    path = root / "jobs" / str(job["id"]) / "checkpoints" / "iter-0010-attempt-1.pt"
    path.write_bytes(b"ten" * 100)
    jobqueue.record_checkpoint(
        db, lease, 10, str(path.relative_to(root)), path.stat().st_size, sha256_file(path)
    )
    return job["id"], lease


def test_list_checkpoints(client, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    rows = client.get(f"{JOBS}/{job_id}/checkpoints").json()
    assert [c["iteration"] for c in rows] == [1, 10]
    assert rows[1]["download_url"] == f"/api/v1/jobs/{job_id}/checkpoints/10"
    assert rows[1]["sha256"] == hashlib.sha256(b"ten" * 100).hexdigest()
    assert client.get(f"{JOBS}/999/checkpoints").status_code == 404


def test_download_by_iteration_names_the_file_and_sends_its_sha(client, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    r = client.get(f"{JOBS}/{job_id}/checkpoints/1")
    assert r.status_code == 200 and r.content == b"one"
    assert r.headers["content-disposition"] == f'attachment; filename="job-{job_id}-iter-0001.pt"'
    assert r.headers["x-checkpoint-sha256"] == hashlib.sha256(b"one").hexdigest()


def test_download_latest(client, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    r = client.get(f"{JOBS}/{job_id}/checkpoints/latest")
    assert r.status_code == 200 and r.content == b"ten" * 100
    assert f"job-{job_id}-iter-0010.pt" in r.headers["content-disposition"]


def test_no_checkpoint_yet_is_404(client):
    job = submit_train(client)
    r = client.get(f"{JOBS}/{job['id']}/checkpoints/latest")
    assert r.status_code == 404 and "no checkpoint" in r.json()["detail"]
    assert client.get(f"{JOBS}/{job['id']}/checkpoints/3").status_code == 404


@pytest.mark.promise(13)
def test_another_jobs_checkpoint_is_404(client, job_with_checkpoints):
    other = submit_train(client)
    assert client.get(f"{JOBS}/{other['id']}/checkpoints/10").status_code == 404


@pytest.mark.parametrize(
    "tail",
    [
        "../../etc/passwd",
        "..%2F..%2Fetc%2Fpasswd",
        "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
        "%252e%252e%252fetc%252fpasswd",
        "..%5C..%5Cetc%5Cpasswd",
        "1%00",
        "%00",
        "-1",
        "99999999999999999999999",
    ],
)
@pytest.mark.promise(13)
def test_path_tricks_are_4xx(client, job_with_checkpoints, tail):
    job_id, _ = job_with_checkpoints
    r = client.get(f"{JOBS}/{job_id}/checkpoints/{tail}")
    assert 400 <= r.status_code < 500, (tail, r.status_code)
    assert b"root:" not in r.content


@pytest.mark.promise(13)
def test_a_symlinked_checkpoint_is_refused(client, db, settings, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    root = settings.ensure_data_dir()
    target = root / "jobs" / str(job_id) / "checkpoints" / "iter-0001-attempt-1.pt"
    target.unlink()
    target.symlink_to("/etc/passwd")
    r = client.get(f"{JOBS}/{job_id}/checkpoints/1")
    assert r.status_code == 403 and "symlink" in r.json()["detail"]


@pytest.mark.promise(13)
def test_a_row_pointing_outside_the_data_dir_is_refused(client, db, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    with db.write() as s:
        s.execute(
            update(Checkpoint).where(Checkpoint.iteration == 1).values(path="../../etc/passwd")
        )
    r = client.get(f"{JOBS}/{job_id}/checkpoints/1")
    assert r.status_code == 403 and "leaves the data dir" in r.json()["detail"]


@pytest.mark.promise(11, 13)
def test_a_changed_or_missing_file_is_410(client, settings, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "checkpoints"
    (folder / "iter-0001-attempt-1.pt").write_bytes(b"two")  # same size, other bytes
    r = client.get(f"{JOBS}/{job_id}/checkpoints/1")
    assert r.status_code == 410 and "sha256" in r.json()["detail"]
    os.remove(folder / "iter-0010-attempt-1.pt")
    r = client.get(f"{JOBS}/{job_id}/checkpoints/10")
    assert r.status_code == 410 and "missing" in r.json()["detail"]


@pytest.mark.promise(9, 13)
def test_temp_files_being_written_are_not_served(client, settings, job_with_checkpoints):
    job_id, _ = job_with_checkpoints
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "checkpoints"
    (folder / "iter-0020-attempt-1.pt.tmp123").write_bytes(b"partial")
    assert client.get(f"{JOBS}/{job_id}/checkpoints/20").status_code == 404
    assert [c["iteration"] for c in client.get(f"{JOBS}/{job_id}/checkpoints").json()] == [1, 10]


def test_artifacts_list_and_download(client, db, settings, job_with_checkpoints):
    job_id, lease = job_with_checkpoints
    root = settings.ensure_data_dir()
    path = root / "jobs" / str(job_id) / "artifacts" / "results.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"ok": true}')
    artifact = jobqueue.record_artifact(
        db,
        lease,
        "results.json",
        str(path.relative_to(root)),
        path.stat().st_size,
        sha256_file(path),
        "application/json",
    )
    (row,) = client.get(f"{JOBS}/{job_id}/artifacts").json()
    assert row["name"] == "results.json" and row["id"] == artifact.id
    r = client.get(row["download_url"])
    assert r.status_code == 200 and r.json() == {"ok": True}
    assert f'filename="job-{job_id}-results.json"' in r.headers["content-disposition"]
    other = submit_train(client)
    assert client.get(f"{JOBS}/{other['id']}/artifacts/{artifact.id}").status_code == 404
    assert client.get(f"{JOBS}/{job_id}/artifacts/999").status_code == 404
    assert client.get(f"{JOBS}/{job_id}/artifacts/..%2F..%2Fetc").status_code == 404
