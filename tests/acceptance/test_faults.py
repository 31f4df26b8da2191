"""Faults on a real `rolah serve`: SIGKILL mid-checkpoint-save, many times; stop and restart.

1. One worker, one job saving a checkpoint every iteration; `kill -9` of the
   worker holding it at seeded random moments, most of them while a checkpoint
   temp file exists. After every kill each listed checkpoint is complete (its
   file exists, matches its sha256, is what the API serves, loads with
   weights_only) and no temp file is registered; at the end the job has one
   metric per iteration and its final checkpoint is bit-identical to an
   uninterrupted run of the same config (docs/promises.md, promises 2, 9, 10, 11).
2. `rolah serve` stopped (SIGTERM, or SIGKILL of it and every worker) while
   jobs run and started again on the same data dir: no job lost or
   duplicated, the running ones resume from their last checkpoint.
"""

from __future__ import annotations

import hashlib
import os
import random
import re
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch

from server.db import Database
from server.models import Checkpoint, Job
from tests.helpers.api import TINY_TRAIN
from tests.helpers.service import (
    FAST_LEASES,
    Service,
    alive,
    get_job,
    start_service,
    stop_service,
    submit_train,
    wait_for,
)
from worker.rl.checkpoint import load_checkpoint

NO_LIVE = {"ROLAH_LIVE_VIEW": "false"}  # the live view is not under test; it costs CPU
FLAGS = [*FAST_LEASES, "--max-retries", "100"]
TIMING = {"wall_time_s", "elapsed_s", "collect_s", "update_s"}
"""Metric fields that measure time, so differ between any two runs."""


# --- helpers ----------------------------------------------------------------------------


def _wait_succeeded(c: httpx.Client, job_id: int, timeout: float) -> dict[str, Any]:
    def done() -> dict[str, Any] | None:
        job = get_job(c, job_id)
        assert job["status"] not in ("failed", "cancelled"), job
        return job if job["status"] == "succeeded" else None

    job: dict[str, Any] = wait_for(done, timeout, f"job {job_id} to succeed", every=0.5)
    return job


def _metrics(c: httpx.Client, job_id: int) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = c.get(f"/api/v1/jobs/{job_id}/metrics").json()["items"]
    return items


def _checkpoints(c: httpx.Client, job_id: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()
    return rows


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(") ", 1)[1].split()[1])


def _worker_pid(c: httpx.Client, service: Service, worker_id: str) -> int:
    """The pid of one of this service's workers (checked to be a child of our `rolah serve`)."""
    (row,) = [w for w in service.workers(c) if w["id"] == worker_id]
    pid = int(row["pid"])
    assert _ppid(pid) == service.proc.pid, f"worker {worker_id} (pid {pid}) is not ours"
    return pid


def _assert_checkpoints_complete(
    c: httpx.Client, service: Service, db: Database, job_id: int
) -> list[dict[str, Any]]:
    """Every listed checkpoint: its file exists, matches its sha256, is served, loads."""
    rows = _checkpoints(c, job_id)
    folder = service.data_dir / "jobs" / str(job_id) / "checkpoints"
    for row in rows:
        file = folder / f"iter-{row['iteration']:04d}-attempt-{row['attempt']}.pt"
        assert file.is_file(), f"checkpoint row {row} has no file"
        data = file.read_bytes()
        assert len(data) == row["size"] and hashlib.sha256(data).hexdigest() == row["sha256"]
        served = c.get(row["download_url"])
        assert served.status_code == 200 and served.content == data, row
        assert load_checkpoint(file)["iteration"] == row["iteration"]  # weights_only=True
    with db.read() as s:
        paths = [p for (p,) in s.query(Checkpoint.path).filter(Checkpoint.job_id == job_id)]
    assert len(paths) == len(rows)
    assert all(re.fullmatch(r"iter-\d{4}-attempt-\d+\.pt", Path(p).name) for p in paths), paths
    return rows


def _differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Paths where two checkpoint archives differ (tensors compared with torch.equal)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        same = isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and torch.equal(a, b)
        return [] if same else [where]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where} keys"]
        return [d for k in a for d in _differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return [f"{where} length"]
        pairs = enumerate(zip(a, b, strict=True))
        return [d for i, (x, y) in pairs for d in _differences(x, y, f"{where}/{i}")]
    if hasattr(a, "shape") and hasattr(b, "shape"):  # numpy arrays in the engine state
        return [] if a.shape == b.shape and (a == b).all() else [where]
    return [] if a == b else [where]


def _download(c: httpx.Client, job_id: int, to: Path) -> dict[str, Any]:
    r = c.get(f"/api/v1/jobs/{job_id}/checkpoints/latest")
    assert r.status_code == 200, r.text
    to.write_bytes(r.content)
    return load_checkpoint(to)


# --- 1. SIGKILL during checkpoint saves -------------------------------------------------

KILL_TRAIN = {**TINY_TRAIN, "iterations": 16, "checkpoint_interval": 1, "seed": 11}
KILLS = 6
SEED = 20260206


def _names(folder: Path) -> set[str]:
    return set(os.listdir(folder)) if folder.is_dir() else set()


def _kill_when(
    mode: str, rng: random.Random, folder: Path, attempt: int, pid: int, deadline: float
) -> set[str]:
    """SIGKILL `pid` at a moment picked by `mode`; returns the new temp files just before."""
    initial = _names(folder)
    seen = initial
    skip = rng.randint(0, 3)  # let this many saves complete first, so the kills move along
    delay = rng.uniform(0.0, 10.0)  # from the claim: in the start-up or in some iteration
    started = time.monotonic()
    while time.monotonic() < deadline:
        names = _names(folder)
        new = names - seen
        temps = {n for n in new if n.startswith(".tmp")}
        if mode == "delay":
            fire = time.monotonic() - started >= delay
        elif mode == "temp file":  # inside torch.save / fsync, before os.replace
            fire = bool(temps) and skip == 0
        else:  # "new file": after os.replace, before (or just after) the row's commit
            fire = any(n.endswith(f"-attempt-{attempt}.pt") for n in new) and skip == 0
        if fire:
            os.kill(pid, signal.SIGKILL)
            return {n for n in names - initial if n.startswith(".tmp")}
        if mode != "delay" and any(n.endswith(f"-attempt-{attempt}.pt") for n in new):
            skip -= 1  # a save completed: count it off
            seen = names
        elif mode == "delay":
            seen = names
        time.sleep(0.001)
    raise AssertionError(f"no moment for a {mode!r} kill came")


@pytest.mark.slow  # about 95 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(2, 9, 10)
def test_sigkill_during_checkpoint_saves_loses_nothing_and_resumes_bit_exactly(
    tmp_path: Path, figures: Any
) -> None:
    rng = random.Random(SEED)
    service = start_service(
        tmp_path / "data", tmp_path / "serve.log", workers=1, flags=FLAGS, extra_env=NO_LIVE
    )
    db = Database(service.url)
    kills: list[dict[str, Any]] = []
    try:
        with service.client() as c:
            job_id = submit_train(c, KILL_TRAIN)["id"]
            folder = service.data_dir / "jobs" / str(job_id) / "checkpoints"
            while len(kills) < KILLS:
                attempt = len(kills) + 1

                def holding(attempt: int = attempt) -> dict[str, Any] | None:
                    job = get_job(c, job_id)
                    assert job["status"] != "succeeded", f"finished after {len(kills)} kills"
                    ok = job["status"] == "running" and job["attempt"] == attempt
                    return job if ok else None

                running = wait_for(holding, 120, f"attempt {attempt} to run", every=0.1)
                pid = _worker_pid(c, service, running["worker_id"])
                mode = rng.choice(["temp file", "temp file", "new file", "delay"])
                before_kill = _kill_when(mode, rng, folder, attempt, pid, time.monotonic() + 120)
                wait_for(lambda: not alive(pid), 30, "the worker to die")  # noqa: B023 (called here)
                after = {n for n in _names(folder) if n.startswith(".tmp")}
                mid_save = bool(before_kill & after)  # its temp file outlived the worker
                rows = _assert_checkpoints_complete(c, service, db, job_id)
                last = rows[-1]["iteration"] if rows else 0
                registered = {f"iter-{r['iteration']:04d}-attempt-{r['attempt']}.pt" for r in rows}
                unregistered = {  # renamed into place, killed before its row was committed
                    n for n in _names(folder) if n.endswith(f"-attempt-{attempt}.pt")
                } - registered
                kills.append(
                    {
                        "mode": mode,
                        "mid_save": mid_save,
                        "before_row": bool(unregistered),
                        "last_checkpoint": last,
                    }
                )
            done = _wait_succeeded(c, job_id, 300)
            rows = _assert_checkpoints_complete(c, service, db, job_id)
            metrics = _metrics(c, job_id)
            events = c.get(f"/api/v1/jobs/{job_id}/events").json()
            faulted = _download(c, job_id, tmp_path / "faulted.pt")

            reference_id = submit_train(c, KILL_TRAIN)["id"]  # the same config, no kills
            reference = _wait_succeeded(c, reference_id, 300)
            straight = _download(c, reference_id, tmp_path / "straight.pt")
            reference_metrics = _metrics(c, reference_id)
    finally:
        stop_service(service)
        db.dispose()
    print(f"\nkills: {kills}")
    print(f"kills that landed while a temp file existed: {sum(k['mid_save'] for k in kills)}")
    print(f"kills between os.replace and the row's commit: {sum(k['before_row'] for k in kills)}")
    print(f"files left in {folder.name}/: {sorted(os.listdir(folder))}")
    total = KILL_TRAIN["iterations"]
    assert any(k["mid_save"] for k in kills), "no kill landed inside a save: the test lost its aim"
    assert done["attempt"] == KILLS + 1 and done["crash_count"] == KILLS, done
    assert sum("lease expired" in (e["message"] or "") for e in events) == KILLS
    assert done["result"]["resumed_from"] == kills[-1]["last_checkpoint"]
    assert [m["iteration"] for m in metrics] == list(range(1, total + 1))
    assert rows[-1]["iteration"] == total and faulted["iteration"] == total
    kept = {f"iter-{r['iteration']:04d}-attempt-{r['attempt']}.pt" for r in rows}
    assert set(os.listdir(folder)) == kept  # torn and uncommitted files of killed attempts gone
    figures.record("sigkills", len(kills))
    figures.record("mid_save", sum(k["mid_save"] for k in kills))
    figures.record("between_rename_and_commit", sum(k["before_row"] for k in kills))
    assert reference["attempt"] == 1 and straight["iteration"] == total
    for key in ("agent", "herd", "agent_value", "herd_values"):
        assert not _differences(faulted[key], straight[key], key), f"{key} differs"
    everything = {k: v for k, v in faulted.items() if k not in ("system", "elapsed_s")}
    assert not _differences(everything, {k: straight[k] for k in everything})
    for got, want in zip(metrics, reference_metrics, strict=True):  # every attempt's numbers
        assert {k: v for k, v in got["data"].items() if k not in TIMING} == {
            k: v for k, v in want["data"].items() if k not in TIMING
        }, got["iteration"]


# --- 2. stopping and restarting `rolah serve` -------------------------------------------

RESTART_TRAIN = {**TINY_TRAIN, "iterations": 8, "checkpoint_interval": 1}
RESTART_FLAGS = [*FLAGS, "--keep-checkpoints", "0"]  # every row stays: resume points show


def _hard_stop(c: httpx.Client, service: Service) -> None:
    """SIGKILL `rolah serve` and every one of its workers, as a power cut would."""
    pids = [int(w["pid"]) for w in service.workers(c) if w["alive"]]
    pids = [p for p in pids if alive(p) and _ppid(p) == service.proc.pid]
    assert pids
    service.proc.send_signal(signal.SIGKILL)
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    service.proc.wait(timeout=30)
    wait_for(lambda: not [p for p in pids if alive(p)], 30, "the workers to die")


@pytest.mark.slow  # about 40 s; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 2, 10)
@pytest.mark.parametrize("stop", ["sigterm", "sigkill"])
def test_restarting_the_service_while_jobs_run_loses_no_job(tmp_path: Path, stop: str) -> None:
    data = tmp_path / "data"
    first = start_service(data, tmp_path / "serve-1.log", flags=RESTART_FLAGS, extra_env=NO_LIVE)
    services = [first]
    try:
        with first.client() as c:
            ids = [submit_train(c, {**RESTART_TRAIN, "seed": s})["id"] for s in range(3)]

            def two_running_with_checkpoints() -> bool:
                running = [i for i in ids if get_job(c, i)["status"] == "running"]
                return len(running) >= 2 and all(_checkpoints(c, i) for i in running)

            wait_for(two_running_with_checkpoints, 180, "two running jobs with checkpoints")
            if stop == "sigterm":
                pids = [int(w["pid"]) for w in first.workers(c) if w["alive"]]
                first.proc.send_signal(signal.SIGTERM)
                assert first.proc.wait(timeout=60) == 0
                assert not [p for p in pids if alive(p)]
            else:
                _hard_stop(c, first)

        db = Database(first.url)
        with db.read() as s:
            at_stop = {i: s.get(Job, i) for i in ids}
            resume_points = {
                i: max([ck.iteration for ck in s.query(Checkpoint).filter_by(job_id=i)], default=0)
                for i in ids
            }
        db.dispose()
        # A fast job can finish between the wait and the stop, and its worker claim the
        # third job, which is then interrupted before its first checkpoint: both are legal.
        finished = [i for i, j in at_stop.items() if j is not None and j.status == "succeeded"]
        was_running = [
            i for i, j in at_stop.items() if j is not None and j.attempt > 0 and i not in finished
        ]
        resumable = [i for i in was_running if resume_points[i] >= 1]
        assert resumable and len(resumable) + len(finished) >= 2, (finished, resume_points)
        for i in was_running:  # SIGTERM gives the job back; SIGKILL leaves a stale lease
            row = at_stop[i]
            assert row is not None
            want = ("queued", 0) if stop == "sigterm" else ("running", 0)
            assert (row.status, row.crash_count) == want, (i, row.status)

        second = start_service(
            data,
            tmp_path / "serve-2.log",
            flags=RESTART_FLAGS,
            extra_env=NO_LIVE,
            database_url=first.database_url,
        )
        services.append(second)
        with second.client() as c:
            done = {i: _wait_succeeded(c, i, 300) for i in ids}
            listing = c.get("/api/v1/jobs").json()
            metrics = {i: _metrics(c, i) for i in ids}
            checkpoints = {i: _checkpoints(c, i) for i in ids}
            events = {i: c.get(f"/api/v1/jobs/{i}/events").json() for i in ids}
    finally:
        for svc in services:
            stop_service(svc)
    print(f"\n{stop}: running at the stop {was_running}, last checkpoints {resume_points}")
    total = RESTART_TRAIN["iterations"]
    assert listing["count"] == 3 and sorted(j["id"] for j in listing["items"]) == sorted(ids)
    for i in ids:
        job, old = done[i], at_stop[i]
        assert old is not None
        assert [m["iteration"] for m in metrics[i]] == list(range(1, total + 1)), i
        assert [ck["iteration"] for ck in checkpoints[i]] == list(range(1, total + 1)), i
        assert sum(e["to_status"] == "succeeded" for e in events[i]) == 1
        if i in finished:  # finished before the stop: kept, not run again
            assert (job["attempt"], job["result"]) == (old.attempt, old.result), i
            continue
        if i not in was_running:  # still queued at the stop: ran from scratch afterwards
            assert job["result"]["resumed_from"] == 0 and job["attempt"] == old.attempt + 1
            continue
        resumed = resume_points[i]
        assert job["result"]["resumed_from"] == resumed, (i, job["result"])
        assert job["attempt"] == old.attempt + 1
        assert job["crash_count"] == (0 if stop == "sigterm" else 1)
        reason = "stopping" if stop == "sigterm" else "lease expired"
        assert any(reason in (e["message"] or "") for e in events[i]), events[i]
        after = [ck["iteration"] for ck in checkpoints[i] if ck["attempt"] == job["attempt"]]
        assert min(after) == resumed + 1, (i, checkpoints[i])  # not from iteration 0
        assert min(m["iteration"] for m in metrics[i] if m["attempt"] == job["attempt"]) > resumed
