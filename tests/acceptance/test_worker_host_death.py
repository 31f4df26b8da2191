"""A worker "host" dies: two hosts, each its own process group (a `rolah worker` with two
rollout processes), under `rolah serve --workers 0`. SIGKILL of the whole group of the host
running a job, mid-job: the job resumes on the other host from its last committed
checkpoint, and no metric row or committed checkpoint is lost (either backend)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import postgres
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import alive, start_service, stop_service, submit_train, wait_for

FLAGS = ["--lease-seconds", "4", "--reaper-interval", "1", "--grace", "15"]
FLAGS += ["--keep-checkpoints", "0", "--max-retries", "5"]
TRAIN = {**TINY_TRAIN, "iterations": 14, "checkpoint_interval": 1}


def _host(name: str, url: str, data: Path, log: Path) -> subprocess.Popen[bytes]:
    """One worker host: a new session (its own process group) running one worker."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"OMP_NUM_THREADS": "1", "ROLAH_LIVE_VIEW": "false", "ROLAH_REAPER_INTERVAL_S": "1"}
    cmd = [sys.executable, "-m", "worker.cli", "worker", "--database-url", url]
    cmd += ["--data-dir", str(data), "--worker-id", name, "--worker-cores", "2"]
    cmd += ["--poll-interval", "0.3", "--lease-seconds", "4", "--keep-checkpoints", "0"]
    with open(log, "ab") as f:
        return subprocess.Popen(
            cmd, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )


def _group(pgid: int) -> list[int]:
    """The live processes of a process group (the worker and its rollout processes)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text().rsplit(") ", 1)[1].split()
            except (FileNotFoundError, IndexError):
                continue
            if int(stat[2]) == pgid and stat[0] != "Z":
                out.append(int(entry.name))
    return out


def _checkpoints(c: Any, job_id: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()
    return rows


@pytest.mark.slow  # about 40 s; CI runs it (-m "slow or not slow")
def test_a_dead_worker_host_loses_nothing_and_the_job_moves(tmp_path):
    data = tmp_path / "data"
    url = postgres.fresh_database(tmp_path.name) or f"sqlite:///{(data / 'rolah.db').resolve()}"
    service = start_service(data, tmp_path / "serve.log", 0, FLAGS, {}, url)
    hosts = {n: _host(n, url, data, tmp_path / f"{n}.log") for n in ("host-a", "host-b")}
    try:
        with service.client() as c:
            wait_for(lambda: len(service.workers(c)) == 2, 60, "two worker hosts")
            job = submit_train(c, TRAIN)
            jid = job["id"]

            def running_with_checkpoints() -> dict[str, Any] | None:
                j = c.get(f"/api/v1/jobs/{jid}").json()
                ok = j["status"] == "running" and len(_checkpoints(c, jid)) >= 3
                return j if ok else None

            first = wait_for(running_with_checkpoints, 180, "three checkpoints", every=0.2)
            victim = hosts[first["worker_id"]]
            group = _group(victim.pid)
            assert len(group) >= 3, "the worker and its two rollout processes"
            committed = {r["iteration"]: r["sha256"] for r in _checkpoints(c, jid)}
            os.killpg(victim.pid, signal.SIGKILL)
            victim.wait(timeout=30)
            wait_for(lambda: not [p for p in group if alive(p)], 30, "the whole group gone")

            def succeeded() -> dict[str, Any] | None:
                j = c.get(f"/api/v1/jobs/{jid}").json()
                assert j["status"] in ("queued", "running", "succeeded"), j
                return j if j["status"] == "succeeded" else None

            done = wait_for(succeeded, 300, "the job to succeed elsewhere", every=0.5)
            metrics = c.get(f"/api/v1/jobs/{jid}/metrics").json()["items"]
            rows = _checkpoints(c, jid)
            events = c.get(f"/api/v1/jobs/{jid}/events").json()
    finally:
        for h in hosts.values():
            if h.poll() is None:
                os.killpg(h.pid, signal.SIGTERM)
                h.wait(timeout=60)
        stop_service(service)
    survivor = next(n for n in hosts if n != first["worker_id"])
    assert done["worker_id"] == survivor and done["attempt"] == 2 and done["crash_count"] == 1
    assert [m["iteration"] for m in metrics] == list(range(1, TRAIN["iterations"] + 1))
    by_iteration = {r["iteration"]: r for r in rows}
    assert sorted(by_iteration) == list(range(1, TRAIN["iterations"] + 1))
    for iteration, sha in committed.items():  # every checkpoint committed before the kill
        assert by_iteration[iteration]["sha256"] == sha and by_iteration[iteration]["attempt"] == 1
    for r in rows:
        path = data / "jobs" / str(jid) / "checkpoints"
        path = path / f"iter-{r['iteration']:04d}-attempt-{r['attempt']}.pt"
        assert hashlib.sha256(path.read_bytes()).hexdigest() == r["sha256"]
    assert any("lease expired" in (e["message"] or "") for e in events)
