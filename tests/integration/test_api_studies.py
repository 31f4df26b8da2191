"""Studies over the API (server/api_studies.py, server/studies.py) and their jobs' dependencies
in the queue (server/jobqueue.py): expansion, claim order, cascades, cancel, validation."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server import jobqueue
from server.db import Database
from server.models import Job, JobDependency, JobStatus, Study

SMOKE = Path(__file__).resolve().parents[2] / "studies" / "smoke.json"
LEASE = 60.0


def smoke(**changes: Any) -> dict[str, Any]:
    spec: dict[str, Any] = json.loads(SMOKE.read_text())
    spec.update(changes)
    return spec


def submit(client: TestClient, spec: dict[str, Any], **headers: str) -> dict[str, Any]:
    r = client.post("/api/v1/studies", json=spec, headers=headers)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def counts(db: Database) -> tuple[int, int, int]:
    with db.read() as s:
        return (
            s.scalar(select(func.count()).select_from(Study)) or 0,
            s.scalar(select(func.count()).select_from(Job)) or 0,
            s.scalar(select(func.count()).select_from(JobDependency)) or 0,
        )


def test_a_study_expands_into_a_job_per_step_with_its_dependencies(client, db):
    study = submit(client, smoke())
    steps = study["steps"]
    # 2 methods x 2 seeds: 4 trains, 4 evaluations, 4 cross (each against the other's herd)
    kinds = [s["kind"] for s in steps]
    assert (kinds.count("train"), kinds.count("evaluate"), kinds.count("cross")) == (4, 4, 4)
    assert study["status"] == "queued" and study["progress"]["done"] == 0
    by_step = {s["id"]: s for s in steps}
    with db.read() as s:
        jobs = {j.id: j for j in s.scalars(select(Job))}
        deps = s.execute(select(JobDependency.job_id, JobDependency.needs_job_id)).all()
    for step in steps:
        job = jobs[step["job_id"]]
        assert job.study_id == study["id"] and job.study_step == step["id"]
        needs = {b for a, b in deps if a == job.id}
        assert needs == {by_step[n]["job_id"] for n in step["needs"]}
    train = next(s for s in steps if s["kind"] == "train")
    spec = jobs[train["job_id"]].spec
    assert (spec["method"], spec["seed"], spec["iterations"]) == (train["method"], train["seed"], 3)
    cross = next(s for s in steps if s["kind"] == "cross")
    cspec = jobs[cross["job_id"]].spec
    assert cspec["checkpoint_of_job"] == by_step[cross["needs"][0]]["job_id"]
    assert cspec["cross_herd_of_job"] == by_step[cross["needs"][1]]["job_id"]
    assert counts(db) == (1, 12, 4 + 8)


def test_a_job_is_claimed_only_after_the_jobs_it_needs_succeeded(client, db):
    steps = submit(client, smoke(seeds=[0]))["steps"]
    ids = {s["id"]: s["job_id"] for s in steps}
    claimed = []
    while (c := jobqueue.claim(db, "w", LEASE)) is not None:
        claimed.append(c)
    # only the two trains are claimable: every evaluation needs a train that has not succeeded
    assert sorted(str(c[1].study_step) for c in claimed) == sorted(
        i for i in ids if i.startswith("train/")
    )
    rarl, rolah = sorted(claimed, key=lambda c: str(c[1].study_step))
    jobqueue.finish(db, rarl[0], JobStatus.succeeded)
    c = jobqueue.claim(db, "w", LEASE)
    assert c is not None and c[1].study_step == "evaluate/Hopper-v5/rarl/seed0"
    assert jobqueue.claim(db, "w", LEASE) is None  # the cross steps need rolah's train too
    jobqueue.finish(db, rolah[0], JobStatus.succeeded)
    rest = []
    while (c := jobqueue.claim(db, "w", LEASE)) is not None:
        rest.append(str(c[1].study_step))
    assert sorted(rest) == sorted(
        ["evaluate/Hopper-v5/rolah/seed0", "cross/Hopper-v5/rarl/seed0/rolah"]
        + ["cross/Hopper-v5/rolah/seed0/rarl"]
    )


def test_a_failed_train_cancels_the_steps_that_need_it(client, db):
    study = submit(client, smoke(seeds=[0]))
    first = jobqueue.claim(db, "w", LEASE)
    assert first is not None and first[1].study_step == "train/Hopper-v5/rarl/seed0"
    jobqueue.finish(db, first[0], JobStatus.failed, error="boom")
    got = client.get(f"/api/v1/studies/{study['id']}").json()
    status = {s["id"]: s["status"] for s in got["steps"]}
    assert status["evaluate/Hopper-v5/rarl/seed0"] == "cancelled"
    assert status["cross/Hopper-v5/rarl/seed0/rolah"] == "cancelled"
    assert status["cross/Hopper-v5/rolah/seed0/rarl"] == "cancelled"  # needs rarl's herd
    assert status["train/Hopper-v5/rolah/seed0"] == "queued"
    assert status["evaluate/Hopper-v5/rolah/seed0"] == "queued"
    job = client.get(f"/api/v1/jobs/{got['steps'][2]['job_id']}").json()
    assert "ended failed" in (job["error"] or "")
    assert (job["study_id"], job["study_step"]) == (study["id"], got["steps"][2]["id"])
    assert got["status"] == "running"  # something left to run


def test_cancelling_a_study_cancels_every_unfinished_job(client, db):
    study = submit(client, smoke(seeds=[0]))
    running = jobqueue.claim(db, "w", LEASE)
    assert running is not None
    r = client.post(f"/api/v1/studies/{study['id']}/cancel")
    assert r.status_code == 200, r.text
    steps = r.json()["steps"]
    assert {s["status"] for s in steps if s["job_id"] != running[1].id} == {"cancelled"}
    assert jobqueue.heartbeat(db, running[0], LEASE) is True  # the running one: flagged
    jobqueue.finish(db, running[0], JobStatus.cancelled)
    got = client.get(f"/api/v1/studies/{study['id']}").json()
    assert got["status"] == "cancelled" and got["cancel_requested"] is True
    assert client.post(f"/api/v1/studies/{study['id']}/cancel").status_code == 409


@pytest.mark.parametrize(
    ("change", "loc"),
    [
        ({"train": {"batch_size": -1}}, ["body", "train", "batch_size"]),
        ({"methods": ["rolah", "nope"]}, ["body", "methods[1]"]),
        ({"evaluate": {"episodes": 0}}, ["body", "evaluate", "episodes"]),
        ({"bogus": 1}, ["body", "bogus"]),
        ({"herd_gap_curve": {"iterations": [5]}}, ["body", "herd_gap_curve", "iterations[0]"]),
    ],
)
def test_a_bad_spec_is_a_422_naming_the_field_and_stores_nothing(client, db, change, loc):
    submit(client, smoke(seeds=[0]))
    before = counts(db)
    r = client.post("/api/v1/studies", json=smoke(**change))
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == loc
    assert counts(db) == before


def test_a_study_past_the_queue_limit_is_a_429_and_stores_nothing(client, db):
    before = counts(db)
    r = client.post("/api/v1/studies", json=smoke(seeds=[0, 1, 2, 3]))  # 24 steps > 20
    assert r.status_code == 429 and "24 more to add" in r.json()["detail"]
    assert counts(db) == before


def test_an_idempotency_key_replays_the_study(client, db):
    first = submit(client, smoke(seeds=[0]), **{"Idempotency-Key": "k1"})
    r = client.post("/api/v1/studies", json=smoke(seeds=[0]), headers={"Idempotency-Key": "k1"})
    assert r.status_code == 200 and r.json()["id"] == first["id"]
    assert counts(db)[0] == 1
    other = client.post("/api/v1/studies", json=smoke(seeds=[1]), headers={"Idempotency-Key": "k1"})
    assert other.status_code == 422 and "another request body" in other.json()["detail"]


def test_lists_and_unknown_ids(client):
    a = submit(client, smoke(seeds=[0]))
    b = submit(client, smoke(seeds=[1], name="second"))
    listed = client.get("/api/v1/studies").json()
    assert [s["id"] for s in listed["items"]] == [b["id"], a["id"]] and listed["count"] == 2
    assert listed["items"][0]["steps"] is None and listed["items"][0]["progress"]["steps"] == 6
    assert client.get("/api/v1/studies/999").status_code == 404
    assert client.get(f"/api/v1/studies/{a['id']}/report").status_code == 404  # none yet
    bad = client.get(f"/api/v1/studies/{a['id']}/report/files/..%2Fstudy.json")
    assert bad.status_code == 404
