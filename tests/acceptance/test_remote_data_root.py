"""A worker that mounts the data root at another path than the API's (as a worker host
mounts shared storage): `rolah serve --workers 0` on DIR and `rolah worker --data-dir
MOUNT`, MOUNT a bind mount of DIR. The rows store paths relative to the root, so the API
serves the worker's checkpoints and artifacts from its own path, and no row names either.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from server.db import Database
from server.models import Artifact, Checkpoint
from tests.helpers import postgres
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import start_service, stop_service, submit_train, wait_for

FLAGS = ["--lease-seconds", "10", "--reaper-interval", "1", "--grace", "15"]


@pytest.fixture
def mounted(tmp_path: Path) -> Iterator[tuple[Path, Path]]:
    """(the API's data dir, the same folder bind-mounted at another path)."""
    root, mount = tmp_path / "shared", tmp_path / "mnt" / "rolah"
    root.mkdir()
    mount.mkdir(parents=True)
    done = subprocess.run(["mount", "--bind", str(root), str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"mount --bind refused: {done.stderr.decode().strip()}")
    try:
        yield root, mount
    finally:
        subprocess.run(["umount", str(mount)], check=False)


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_worker_with_its_own_mount_path_shares_the_data_root(mounted, tmp_path):
    root, mount = mounted
    url = postgres.fresh_database(tmp_path.name) or f"sqlite:///{root / 'rolah.db'}"
    service = start_service(root, tmp_path / "serve.log", 0, FLAGS, {}, url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"OMP_NUM_THREADS": "1", "ROLAH_LIVE_VIEW": "false"}
    cmd = [sys.executable, "-m", "worker.cli", "worker", "--database-url", url]
    cmd += ["--data-dir", str(mount), "--worker-cores", "1", "--poll-interval", "0.3"]
    with open(tmp_path / "worker.log", "ab") as log:
        worker = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        with service.client() as c:
            job = submit_train(c, {**TINY_TRAIN, "iterations": 2, "checkpoint_interval": 1})

            def succeeded() -> bool:
                status = c.get(f"/api/v1/jobs/{job['id']}").json()["status"]
                assert status in ("queued", "running", "succeeded"), status
                return status == "succeeded"

            wait_for(succeeded, 180, "the job to succeed", every=0.5)
            latest = c.get(f"/api/v1/jobs/{job['id']}/checkpoints/latest")
            assert latest.status_code == 200
            served = hashlib.sha256(latest.content).hexdigest()
            assert latest.headers["X-Checkpoint-SHA256"] == served
            artifacts = c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()
            assert artifacts and all(c.get(a["download_url"]).status_code == 200 for a in artifacts)
    finally:
        worker.terminate()
        worker.wait(timeout=30)
        stop_service(service)
    db = Database(url)
    with db.read() as s:
        paths = [*s.scalars(select(Checkpoint.path)), *s.scalars(select(Artifact.path))]
    db.dispose()
    assert paths and not [p for p in paths if os.path.isabs(p)], paths
    assert not [p for p in paths if str(mount) in p or str(root) in p]
    worker_files = list((root / "jobs" / str(job["id"]) / "checkpoints").iterdir())
    assert worker_files, "the worker wrote through its mount into the API's root"
