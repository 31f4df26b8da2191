"""A study carried from one machine to the next through its committed results: the newest
checkpoint of each half-trained run, none of a finished one (worker/rl/study/carry.py),
real runs throughout."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl.cli_study import main as study_main
from worker.rl.study.local import StudyDir, replacement_diverges, run_study
from worker.rl.study.spec import StudySpec

pytestmark = pytest.mark.no_database  # files and processes only: one pass

ROOT = Path(__file__).resolve().parents[2]
SMOKE = json.loads((ROOT / "studies" / "smoke.json").read_text())
SPEC: dict[str, Any] = {
    **SMOKE,
    "name": "carry",
    "seeds": [0],
    "train": {**SMOKE["train"], "iterations": 2, "checkpoint_interval": 1},
    "evaluate": {
        "grid": "none",
        "episodes": 2,
        "noise": 0.1,
        "random_adversary": True,
        "worst_adversary_seeds": 0,
        "horizon": 50,
    },
    "cross_validation": {"evaluate": {"episodes": 1}},
}
RARL, ROLAH = "train/Hopper-v5/rarl/seed0", "train/Hopper-v5/rolah/seed0"


def _interrupted_first_machine(tmp_path: Path) -> StudyDir:
    """rarl trained; rolah stopped after its first iteration (its checkpoint 1 kept)."""
    spec = StudySpec.from_dict(SPEC)
    first = StudyDir(tmp_path / "first")
    run_study(spec, first.root, max_steps=2, progress=False)
    steps = {s.id: s for s in first.load_steps()}
    first.record_path(steps[ROLAH]).unlink()
    (first.run_dir("Hopper-v5", "rolah", 0) / "checkpoints" / "iter-000002.pt").unlink()
    return first


def _carry(first: StudyDir, results: Path, capsys: pytest.CaptureFixture[str]) -> str:
    assert study_main(["carry", str(first.root), "--to", str(results)]) == 0
    return capsys.readouterr().out


def test_a_study_goes_on_on_a_new_machine_from_its_carried_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Only the half-trained run's newest checkpoint is carried, whole; the finished train's
    pending evaluations then need a replacement train on the new machine."""
    first, results = _interrupted_first_machine(tmp_path), tmp_path / "results"
    assert "exported 1 steps, carried 1 checkpoints" in _carry(first, results, capsys)
    rolah_latest = "runs/Hopper-v5/rolah-seed0/checkpoints/iter-000001.pt"
    carried = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.pt"))
    assert carried == [rolah_latest]  # rarl finished: its evaluations were left pending
    assert (results / rolah_latest).read_bytes() == (first.root / rolah_latest).read_bytes()
    for name in ("config.json", "metrics.jsonl"):
        assert (results / "runs/Hopper-v5/rolah-seed0" / name).is_file()
    # a new machine: nothing but the results
    second = tmp_path / "second"
    spec_path = tmp_path / "carry.json"
    spec_path.write_text(json.dumps(SPEC))
    args = ["run", str(spec_path), "--out", str(second), "--from", str(results), "--no-progress"]
    assert study_main(args) == 1
    assert "3 failed" in capsys.readouterr().out  # rarl's evaluation and its two crosses
    sd = StudyDir(second)
    steps = {s.id: s for s in sd.load_steps()}
    assert "--retrain-lost" in sd.log_path(steps["evaluate/Hopper-v5/rarl/seed0"]).read_text()
    rolah = sd.record(steps[ROLAH])
    assert rolah is not None and rolah["resumed_from_iteration"] == 1
    assert sd.record(steps["evaluate/Hopper-v5/rarl/seed0"]) is None
    assert study_main([*args, "--retrain-lost"]) == 0
    assert "all done" in capsys.readouterr().out
    rarl_eval = sd.record(steps["evaluate/Hopper-v5/rarl/seed0"])
    assert rarl_eval is not None
    assert rarl_eval["replacement_trains"] == ["runs/Hopper-v5/rarl-seed0.replacement"]
    # every evaluation done: carrying again removes the carried checkpoint
    _carry(sd, results, capsys)
    assert not list(results.rglob("*.pt"))
    assert len(list((results / "steps").glob("*.json"))) == 6


def test_from_needs_an_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec_path = tmp_path / "carry.json"
    spec_path.write_text(json.dumps(SPEC))
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit):
        study_main(
            ["run", str(spec_path), "--out", str(tmp_path / "o"), "--from", str(tmp_path / "empty")]
        )
    assert "--from" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_reproduce_py_carries_and_a_new_machine_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`reproduce.py carry` after a sitting, then `run` with another --runs (a machine that
    kept only the committed results) starts from them: the finished train is not redone as
    a step; its evaluations read a replacement train (--retrain-lost)."""
    from benchmarks.reproduce import main as reproduce

    spec = tmp_path / "carry.json"
    spec.write_text(json.dumps(SPEC))
    monkeypatch.chdir(tmp_path)
    common = ["--spec", str(spec), "--results", str(tmp_path / "committed")]
    first = ["--runs", str(tmp_path / "first"), "--jobs", "1"]
    assert reproduce(["run", *common, *first, "--max-steps", "1"]) == 0
    assert reproduce(["carry", *common, "--runs", str(tmp_path / "first")]) == 0
    assert "carried 0 checkpoints" in capsys.readouterr().out  # a finished train: none
    second = ["--runs", str(tmp_path / "second"), "--jobs", "1", "--retrain-lost"]
    assert reproduce(["run", *common, *second]) == 0
    out = capsys.readouterr().out
    assert "copied" in out and "6/6 steps done (5 run now, 1 already done)" in out
    assert not (
        tmp_path
        / "second"
        / "carry"
        / "runs"
        / "Hopper-v5"
        / "rarl-seed0"
        / "checkpoints"
        / "iter-000001.pt"
    ).exists()


def test_a_half_trained_replacement_is_carried_and_a_finished_one_is_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A finished train whose checkpoint is gone and whose replacement train stopped half
    way: the replacement resumes from its newest checkpoint, so it is carried; once the
    replacement has finished, it is not."""
    first, results = _interrupted_first_machine(tmp_path), tmp_path / "results"
    steps = {s.id: s for s in first.load_steps()}
    rarl_ckpts = first.run_dir("Hopper-v5", "rarl", 0) / "checkpoints"
    replacement = first.replacement_dir("Hopper-v5", "rarl", 0)
    (replacement / "checkpoints").mkdir(parents=True)
    for name in ("config.json", "metrics.jsonl"):
        (replacement / name).write_bytes((rarl_ckpts.parent / name).read_bytes())
    (rarl_ckpts / "iter-000001.pt").rename(replacement / "checkpoints" / "iter-000001.pt")
    for ckpt in rarl_ckpts.glob("*.pt"):
        ckpt.unlink()
    _carry(first, results, capsys)
    carried = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.pt"))
    half = "runs/Hopper-v5/rarl-seed0.replacement/checkpoints/iter-000001.pt"
    assert carried == [half, "runs/Hopper-v5/rolah-seed0/checkpoints/iter-000001.pt"]
    assert (results / half).parents[1].joinpath("metrics.jsonl").is_file()
    final = first.final_checkpoint(steps[RARL], replacement=True)
    final.write_bytes((replacement / "checkpoints" / "iter-000001.pt").read_bytes())
    _carry(first, results, capsys)
    carried = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.pt"))
    assert carried == ["runs/Hopper-v5/rolah-seed0/checkpoints/iter-000001.pt"]


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_a_lost_checkpoint_is_trained_again_once_for_the_steps_that_need_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A finished train whose checkpoints are gone: its steps fail and say --retrain-lost;
    with it, one replacement train (the same config and seed, even with two steps needing
    it at once) serves them all, every record names it, the report lists it, and the
    export and carry keep its training on record."""
    spec, root = StudySpec.from_dict(SPEC), tmp_path / "study"
    run_study(spec, root, progress=False, select=lambda s: s.kind == "train")
    sd = StudyDir(root)
    steps = {s.id: s for s in sd.load_steps()}
    lost = sd.run_dir("Hopper-v5", "rarl", 0)
    for ckpt in (lost / "checkpoints").glob("*.pt"):
        ckpt.unlink()
    refused = run_study(spec, root, progress=False, report=False)
    needs_rarl = sorted(refused.failed)
    assert needs_rarl == [
        "cross/Hopper-v5/rarl/seed0/rolah",
        "cross/Hopper-v5/rolah/seed0/rarl",
        "evaluate/Hopper-v5/rarl/seed0",
    ]
    assert all("--retrain-lost" in refused.failed[i] for i in needs_rarl)
    done = run_study(spec, root, jobs=2, progress=False, retrain_lost=True)
    assert sorted(done.ran) == needs_rarl and not done.failed
    replacement = sd.replacement_dir("Hopper-v5", "rarl", 0)
    assert replacement.name == "rarl-seed0.replacement"
    assert len((replacement / "metrics.jsonl").read_text().splitlines()) == 2  # trained once
    ignore = ("num_procs",)
    own, again = (json.loads((d / "config.json").read_text()) for d in (lost, replacement))
    assert {k: v for k, v in own.items() if k not in ignore} == {
        k: v for k, v in again.items() if k not in ignore
    }
    for step_id in needs_rarl:
        record = sd.record(steps[step_id])
        assert record is not None
        assert record["replacement_trains"] == ["runs/Hopper-v5/rarl-seed0.replacement"]
        assert record["replacement_train_wall_time_s"] >= 0.0
    untouched = sd.record(steps["evaluate/Hopper-v5/rolah/seed0"])
    assert untouched is not None and "replacement_trains" not in untouched
    cross = json.loads(
        (sd.eval_dir(steps["cross/Hopper-v5/rolah/seed0/rarl"]) / "results.json").read_text()
    )
    assert "rarl-seed0.replacement" in json.dumps(cross["disturbances"]["cross_herd"])
    report = json.loads((root / "report" / "report.json").read_text())
    listed = report["cross_validation"]["replacements"]
    assert sorted(r["step"] for r in listed) == needs_rarl
    # trained again on the same machine: the same run again, every logged iteration
    assert all(r["runs"] == {"runs/Hopper-v5/rarl-seed0.replacement": None} for r in listed)
    md = (root / "report" / "report.md").read_text()
    assert "used a replacement train" in md and "the same run again" in md
    log = replacement / "metrics.jsonl"
    records = [json.loads(ln) for ln in log.read_text().splitlines()]
    records[1]["env_steps"] += 1  # as a machine that computes otherwise would log
    log.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert replacement_diverges(replacement) == records[1]["iteration"] == 2
    # one step pending again: the replacement has finished, so carry keeps its training
    # record (the export's) and no checkpoint
    sd.record_path(steps["cross/Hopper-v5/rarl/seed0/rolah"]).unlink()
    results = tmp_path / "results"
    _carry(sd, results, capsys)
    kept = results / "runs/Hopper-v5/rarl-seed0.replacement"
    assert sorted(p.name for p in kept.rglob("*") if p.is_file()) == [
        "config.json",
        "metrics.jsonl",
    ]
    assert not list(results.rglob("*.pt"))
