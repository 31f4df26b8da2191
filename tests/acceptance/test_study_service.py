"""studies/smoke.json through a real `rolah serve --workers 2`, submitted with `rolah study
submit`: a kill -9 of a worker and a restart of the server in the middle lose no finished
step and redo none (attempt counts, finish times), and the report is rolah study run's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers.service import FAST_LEASES, Service, start_service, stop_service, wait_for
from worker.rl.study.local import run_study
from worker.rl.study.spec import StudySpec

SMOKE = Path(__file__).resolve().parents[2] / "studies" / "smoke.json"
NO_LIVE = {"ROLAH_LIVE_VIEW": "false"}
FLAGS = [*FAST_LEASES, "--max-retries", "100"]


def _submit(service: Service) -> int:
    env = {**os.environ, "ROLAH_TOKEN": service.token}
    cmd = [sys.executable, "-m", "worker.cli", "study", "submit", str(SMOKE)]
    out = subprocess.run(
        [*cmd, "--server", service.base], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "12 steps queued" in out.stdout, out.stdout
    return int(out.stdout.split()[1])


def _study(c: httpx.Client, study_id: int) -> dict[str, Any]:
    r = c.get(f"/api/v1/studies/{study_id}")
    assert r.status_code == 200, r.text
    study: dict[str, Any] = r.json()
    assert study["status"] not in ("failed", "cancelled"), study["steps"]
    return study


Finished = dict[str, tuple[int, float]]


def _finished(study: dict[str, Any]) -> Finished:
    """step -> (attempt, finished_at) of every succeeded step."""
    return {
        s["id"]: (s["attempt"], s["finished_at"])
        for s in study["steps"]
        if s["status"] == "succeeded"
    }


def _kill_a_busy_worker(c: httpx.Client, service: Service, study_id: int) -> tuple[int, Finished]:
    """SIGKILL a worker in the middle of a study step; returns its job and the finished steps
    read after the kill. A step that finished between reading the worker list and the kill
    is no kill of an unfinished step, so another busy worker is tried."""

    killed: set[int] = set()

    def busy() -> dict[str, Any] | None:
        rows = [w for w in service.workers(c) if w["pid"] not in killed]
        return next((w for w in rows if w["job_id"] and w["alive"]), None)

    for _ in range(5):
        worker = wait_for(busy, 120, "a worker running a study job")
        killed.add(worker["pid"])
        os.kill(int(worker["pid"]), signal.SIGKILL)
        study = _study(c, study_id)
        job, finished = int(worker["job_id"]), _finished(study)
        if not any(s["job_id"] == job and s["id"] in finished for s in study["steps"]):
            return job, finished
    raise AssertionError("every killed worker had finished its step first")


@pytest.mark.slow  # about 50 s; CI runs it (-m "slow or not slow")
def test_a_study_survives_a_killed_worker_and_a_restarted_server(tmp_path):
    data = tmp_path / "data"
    service = start_service(data, tmp_path / "serve.log", flags=FLAGS, extra_env=NO_LIVE)
    try:
        study_id = _submit(service)
        with service.client() as c:
            wait_for(lambda: len(_finished(_study(c, study_id))) >= 2, 240, "two finished steps")
            killed_job, before_kill = _kill_a_busy_worker(c, service, study_id)
            wait_for(lambda: len(_finished(_study(c, study_id))) >= 6, 240, "six finished steps")
            before_stop = _finished(_study(c, study_id))
        stop_service(service)  # SIGTERM: running jobs go back to the queue
        service = start_service(
            data,
            tmp_path / "serve.log",
            flags=FLAGS,
            extra_env=NO_LIVE,
            database_url=service.database_url,
        )
        with service.client() as c:
            before_restart = _finished(_study(c, study_id))
            done = wait_for(
                lambda: (s := _study(c, study_id))["status"] == "succeeded" and s,
                300,
                "the study to succeed",
                every=1.0,
            )
            wait_for(lambda: _study(c, study_id)["report_steps"] == 12, 60, "the last report")
            rep = c.get(f"/api/v1/studies/{study_id}/report").json()
            md = c.get(rep["files"]["report.md"]).text
    finally:
        stop_service(service)

    after = _finished(done)
    assert len(after) == 12
    assert before_kill.keys() <= before_stop.keys() <= before_restart.keys()
    for step, seen in {**before_kill, **before_stop, **before_restart}.items():
        assert after[step] == seen, f"{step} was redone: {seen} -> {after[step]}"
    killed = next(s for s in done["steps"] if s["job_id"] == killed_job)
    assert killed["id"] not in before_kill and killed["attempt"] >= 2  # redone, as unfinished
    assert "## Study smoke: 12/12 steps done" in md

    local = tmp_path / "local"
    run_study(StudySpec.from_dict(json.loads(SMOKE.read_text())), local, progress=False)
    ours = json.loads((local / "report" / "report.json").read_text())
    assert rep["report"]["table"] == ours["table"]
    assert rep["report"]["cross_validation"]["table"] == ours["cross_validation"]["table"]
