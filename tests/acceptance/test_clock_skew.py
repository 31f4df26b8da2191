"""Workers whose clocks are off by +120 s and -120 s (libfaketime) share one PostgreSQL queue
with an API whose clock is right: leases, heartbeats and the reaper read the database's
clock (server/jobqueue.py, database_time), so no job is reaped, retried or run twice.

With the hosts' clocks, the slow worker's leases would have expired 110 s before it took
them (the reaper re-queues them at once) and the fast worker's would outlive it by 120 s.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import postgres
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import alive, start_service, stop_service, submit_train, wait_for

pytestmark = pytest.mark.postgresql_only

LEASE = ["--lease-seconds", "10"]  # > a first import under load; << the 120 s skew
SKEWS = ("+120s", "-120s")
JOBS = 6


def _skewed_worker(skew: str, url: str, data: Path, log: Path) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"OMP_NUM_THREADS": "1", "ROLAH_LIVE_VIEW": "false", "ROLAH_REAPER_INTERVAL_S": "1"}
    env |= {"FAKETIME_DONT_FAKE_MONOTONIC": "1"}  # sleeps and timeouts stay real
    cmd = ["faketime", "-f", skew, sys.executable, "-m", "worker.cli", "worker"]
    cmd += ["--database-url", url, "--data-dir", str(data), "--poll-interval", "0.3", *LEASE]
    cmd += ["--worker-id", f"skewed{skew}", "--worker-cores", "1"]
    with open(log, "ab") as f:
        return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)


def _events(c: Any, job_id: int) -> list[str]:
    return [e["message"] or "" for e in c.get(f"/api/v1/jobs/{job_id}/events").json()]


@pytest.mark.skipif(shutil.which("faketime") is None, reason="needs faketime (scripts/setup.sh)")
def test_skewed_worker_clocks_lose_and_duplicate_nothing(server, tmp_path):
    url = postgres.create_database(server.admin_url, "clock_skew")
    data = tmp_path / "data"
    flags = [*LEASE, "--reaper-interval", "1", "--grace", "15"]
    service = start_service(data, tmp_path / "serve.log", 0, flags, {}, url)
    workers = [_skewed_worker(s, url, data, tmp_path / f"worker{s}.log") for s in SKEWS]
    try:
        with service.client() as c:
            rows = wait_for(lambda: len(service.workers(c)) == 2 and service.workers(c), 60, "2")
            clock = c.get("/api/v1/workers").json()
            assert all(w["alive"] for w in clock), clock  # heartbeats in the database's time
            jobs = [
                submit_train(c, {**TINY_TRAIN, "iterations": 4, "seed": i}) for i in range(JOBS)
            ]

            def finished() -> list[dict[str, Any]] | None:
                got = [c.get(f"/api/v1/jobs/{j['id']}").json() for j in jobs]
                assert all(g["status"] in ("queued", "running", "succeeded") for g in got), got
                return got if all(g["status"] == "succeeded" for g in got) else None

            done = wait_for(finished, 300, "every job to succeed", every=0.5)
            ran_on = {g["worker_id"] for g in done}
            for g in done:
                assert (g["attempt"], g["crash_count"]) == (1, 0), g
                assert not [m for m in _events(c, g["id"]) if "lease expired" in m]
                items = c.get(f"/api/v1/jobs/{g['id']}/metrics").json()["items"]
                assert [m["iteration"] for m in items] == [1, 2, 3, 4]
            assert len({w["pid"] for w in rows}) == 2  # two processes, each its row
    finally:
        for w in workers:
            if w.poll() is None:
                w.terminate()
                w.wait(timeout=30)
        stop_service(service)
    assert ran_on == {f"skewed{s}" for s in SKEWS}, ran_on  # both clocks took jobs
    assert all(not alive(w.pid) for w in workers)
