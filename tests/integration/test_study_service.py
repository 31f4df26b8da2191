"""A study through the service with a real worker (in process): every step runs after the
steps it needs, the report appears and fills in, and its tables equal `rolah study run`'s
for the same spec (worker/study_report.py, worker/rl/study/local.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select, update

from server.db import Database
from server.models import Checkpoint, Job, JobEvent, Study
from tests.helpers.configs import GAP_EVALUATE
from worker.rl.study.local import run_study
from worker.rl.study.spec import StudySpec
from worker.runner import Runner

SMOKE = Path(__file__).resolve().parents[2] / "studies" / "smoke.json"


def tables(report: dict[str, Any]) -> dict[str, Any]:
    """What a study's report says about the agents: Table 1, its tests, the cross table, the
    herd gap and the herd diagnostics (less where each run's directory lies)."""
    diagnostics = json.loads(json.dumps(report["herd_diagnostics"]))
    for d in diagnostics:
        for run in d["runs"]:
            run.pop("run_dir")
    return {
        "table": report["table"],
        "comparisons": report["comparisons"],
        "cross": report["cross_validation"]["table"],
        "herd_gap": report["herd_gap"],
        "herd_diagnostics": diagnostics,
        "learning_curves": report["learning_curves"],
    }


def claim_order(db: Database) -> list[tuple[str, float]]:
    """(step, time it was claimed) of every study job, by claim time."""
    with db.read() as s:
        rows = s.execute(
            select(Job.study_step, JobEvent.at)
            .join(JobEvent, JobEvent.job_id == Job.id)
            .where(JobEvent.to_status == "running")
            .order_by(JobEvent.id)
        ).all()
    return [(str(step), float(at)) for step, at in rows]


@pytest.mark.slow  # about 50 s; CI runs it (-m "slow or not slow")
def test_a_study_runs_through_a_worker_and_matches_the_local_runner(client, db, settings, tmp_path):
    spec = json.loads(SMOKE.read_text())
    r = client.post("/api/v1/studies", json=spec)
    assert r.status_code == 201, r.text
    study = r.json()
    assert client.get(f"/api/v1/studies/{study['id']}/report").status_code == 404

    Runner(settings, "w1").run(once=True)

    got = client.get(f"/api/v1/studies/{study['id']}").json()
    assert got["status"] == "succeeded", [(s["id"], s["status"]) for s in got["steps"]]
    assert got["progress"]["done"] == got["progress"]["steps"] == 12
    assert all(s["attempt"] == 1 for s in got["steps"])
    # every step was claimed after each step it needs had finished
    finished = {s["id"]: s["finished_at"] for s in got["steps"]}
    claimed = dict(claim_order(db))
    for s in got["steps"]:
        assert all(claimed[s["id"]] >= finished[n] for n in s["needs"]), s["id"]

    rep = client.get(f"/api/v1/studies/{study['id']}/report").json()
    assert {"report.md", "report.json"} <= set(rep["files"])
    assert any(name.endswith(".png") for name in rep["files"])
    md = client.get(rep["files"]["report.md"])
    assert md.status_code == 200 and "## Study smoke: 12/12 steps done" in md.text
    service = rep["report"]
    cells = [c for row in service["table"]["rows"] for c in row["cells"].values() if c]
    assert cells and all(c["n"] == 2 for c in cells)  # both seeds of each method

    local = run_study(StudySpec.from_dict(spec), tmp_path / "local", jobs=1, progress=False)
    assert local.done == 12
    local_report = json.loads((tmp_path / "local" / "report" / "report.json").read_text())
    assert service["herd_diagnostics"], "the service's runs' metrics reached the report"
    # the learning curves: each iteration's mean over seeds of the runs' stored metrics
    for entry in service["learning_curves"]:
        jobs = [
            s["job_id"]
            for s in got["steps"]
            if s["kind"] == "train" and s["method"] == entry["column"]
        ]
        last = [client.get(f"/api/v1/jobs/{j}/metrics").json()["items"][-1]["data"] for j in jobs]
        curve = entry["curves"]["undisturbed_return"]
        assert curve["iterations"][-1] == 3 and curve["n"][-1] == 2
        expected = sum(m["undisturbed_return"] for m in last) / 2
        assert curve["mean"][-1] == pytest.approx(expected, rel=1e-12)
    assert "learning_curves.png" in rep["files"]
    assert tables(service) == tables(local_report)

    # a worker killed between a job's finish and its report: an idle worker regenerates it
    report_dir = settings.data_dir / "studies" / str(study["id"]) / "report"
    shutil.rmtree(report_dir)
    with db.write() as s:
        s.execute(update(Study).values(reported_steps=11))
    Runner(settings, "w2").run(once=True)
    again = json.loads((report_dir / "report.json").read_text())
    assert tables(again) == tables(service)
    with db.read() as s:
        assert s.scalar(select(Study.reported_steps)) == 12


def gap_study(**changes: Any) -> dict[str, Any]:
    """The smoke study on seed 0, cut to what a herd-gap point at iteration 1 needs."""
    return {
        **json.loads(SMOKE.read_text()),
        "seeds": [0],
        "evaluate": GAP_EVALUATE,
        "cross_validation": {"methods": []},
        "herd_gap_curve": {"iterations": [1], "evaluate": {"worst_adversary_seeds": 1}},
        **changes,
    }


def submit_study(client: Any, spec: dict[str, Any]) -> dict[str, Any]:
    r = client.post("/api/v1/studies", json=spec)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


@pytest.mark.slow  # about 20 s; CI runs it (-m "slow or not slow")
def test_herd_gap_points_run_through_a_worker_on_checkpoints_kept_past_pruning(
    client, db, settings, tmp_path
):
    """keep_checkpoints 1 would drop iteration 1's checkpoint at iteration 2; the point's
    job names it, so the train job keeps it until the point has run, and the curve equals
    the local runner's. Then the spare goes, row and file."""
    spec = gap_study()
    study = submit_study(client, spec)
    keep_one = settings.model_copy(update={"keep_checkpoints": 1})
    Runner(keep_one, "w1").run(once=True, max_jobs=2)  # the two trains come first
    steps = {s["id"]: s for s in client.get(f"/api/v1/studies/{study['id']}").json()["steps"]}
    trains = {m: steps[f"train/Hopper-v5/{m}/seed0"]["job_id"] for m in ("rarl", "rolah")}
    spared = {}
    for method, train in trains.items():
        assert steps[f"train/Hopper-v5/{method}/seed0"]["status"] == "succeeded"
        kept = client.get(f"/api/v1/jobs/{train}/checkpoints").json()
        assert [c["iteration"] for c in kept] == [1, 3]  # 2 pruned, 1 spared for the point
        with db.read() as s:
            row = s.scalars(select(Checkpoint).where(Checkpoint.job_id == train)).first()
        assert row is not None and row.iteration == 1
        spared[method] = Path(settings.data_dir) / row.path
        assert spared[method].is_file()
    Runner(keep_one, "w1").run(once=True)
    got = client.get(f"/api/v1/studies/{study['id']}").json()
    assert got["status"] == "succeeded", [(s["id"], s["status"]) for s in got["steps"]]
    steps = {s["id"]: s for s in got["steps"]}
    for method, train in trains.items():
        kept = client.get(f"/api/v1/jobs/{train}/checkpoints").json()
        assert [c["iteration"] for c in kept] == [3]  # the point ran: its spare is gone
        assert not spared[method].exists()
        assert steps[f"gap/Hopper-v5/{method}/seed0/iter1"]["iteration"] == 1
        gap = steps[f"gap/Hopper-v5/{method}/seed0/iter1"]["job_id"]
        assert client.get(f"/api/v1/jobs/{gap}").json()["spec"]["checkpoint_iteration"] == 1
    service = client.get(f"/api/v1/studies/{study['id']}/report").json()
    assert "herd_gap_curve.png" in service["files"]
    curve = service["report"]["herd_gap_curve"]
    assert curve["rows"][0]["iterations"] == [1, 3]
    run_study(StudySpec.from_dict(spec), tmp_path / "local", jobs=1, progress=False)
    local = json.loads((tmp_path / "local" / "report" / "report.json").read_text())
    assert curve == local["herd_gap_curve"]


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_cancelled_herd_gap_point_leaves_no_spared_checkpoint(client, db, settings):
    """A point cancelled while queued never reaches a worker; an idle worker's sweep drops
    the checkpoint its train kept for it all the same, row and file."""
    study = submit_study(client, gap_study(methods=["rolah"]))["id"]
    keep_one = settings.model_copy(update={"keep_checkpoints": 1})
    Runner(keep_one, "w1").run(once=True, max_jobs=1)  # the train only
    steps = {s["id"]: s for s in client.get(f"/api/v1/studies/{study}").json()["steps"]}
    train = steps["train/Hopper-v5/rolah/seed0"]["job_id"]
    with db.read() as s:
        spared = s.scalars(
            select(Checkpoint).where(Checkpoint.job_id == train, Checkpoint.iteration == 1)
        ).one()
    file = Path(settings.data_dir) / spared.path
    assert file.is_file()
    assert client.post(f"/api/v1/studies/{study}/cancel").status_code == 200
    steps = {s["id"]: s for s in client.get(f"/api/v1/studies/{study}").json()["steps"]}
    assert steps["gap/Hopper-v5/rolah/seed0/iter1"]["status"] == "cancelled"
    Runner(keep_one, "w1").run(once=True)  # nothing to claim: idle, it sweeps
    kept = client.get(f"/api/v1/jobs/{train}/checkpoints").json()
    assert [c["iteration"] for c in kept] == [3]
    assert not file.exists()
