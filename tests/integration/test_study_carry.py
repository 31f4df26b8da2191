"""A study carried from one machine to the next through its committed results: slimmed
final checkpoints for pending evaluations, whole ones for half-trained runs
(worker/rl/study/carry.py), real runs throughout."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl.checkpoint import CheckpointError, load_agent, load_herd
from worker.rl.cli_study import main as study_main
from worker.rl.study.export import relative_paths
from worker.rl.study.local import StudyDir, replacement_diverges, run_study
from worker.rl.study.spec import StudySpec
from worker.rl.trainer import HerdTrainer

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
    first, results = _interrupted_first_machine(tmp_path), tmp_path / "results"
    assert "exported 1 steps, carried 2 checkpoints" in _carry(first, results, capsys)
    rarl_final = "runs/Hopper-v5/rarl-seed0/checkpoints/iter-000002.pt"
    rolah_latest = "runs/Hopper-v5/rolah-seed0/checkpoints/iter-000001.pt"
    carried = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.pt"))
    assert carried == [rarl_final, rolah_latest]
    whole = (first.root / rarl_final).stat().st_size
    assert (results / rarl_final).stat().st_size < 0.6 * whole  # no value nets, no Adam
    # the slimmed checkpoint acts as the whole one, and cannot resume training
    a, b = load_agent(first.root / rarl_final), load_agent(results / rarl_final)
    obs = a.normalizer.mean + 0.5
    assert (a.act(obs) == b.act(obs)).all()
    herd_a, herd_b = load_herd(first.root / rarl_final), load_herd(results / rarl_final)
    for p, q in zip(herd_a, herd_b, strict=True):
        for x, y in zip(p.state_dict().values(), q.state_dict().values(), strict=True):
            assert (x == y).all()
    with pytest.raises(CheckpointError, match="slimmed"):
        HerdTrainer.from_checkpoint(str(results / rarl_final))
    # a new machine: nothing but the results
    second = tmp_path / "second"
    spec_path = tmp_path / "carry.json"
    spec_path.write_text(json.dumps(SPEC))
    args = ["run", str(spec_path), "--out", str(second), "--from", str(results)]
    assert study_main([*args, "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "6/6 steps done (5 run now, 1 already done); all done" in out
    sd = StudyDir(second)
    steps = {s.id: s for s in sd.load_steps()}
    rolah = sd.record(steps[ROLAH])
    assert rolah is not None and rolah["resumed_from_iteration"] == 1
    # the same evaluation of rarl from the whole checkpoint on the first machine (paths aside)
    run_study(StudySpec.from_dict(SPEC), first.root, progress=False)
    rarl_eval = "evaluations/Hopper-v5/rarl-seed0/results.json"
    here = json.loads((sd.root / rarl_eval).read_text())["disturbances"]
    there = json.loads((first.root / rarl_eval).read_text())["disturbances"]
    assert relative_paths(here, sd.root.resolve()) == relative_paths(there, first.root.resolve())
    # every evaluation done: carrying again removes the carried checkpoints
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
    kept only the committed results) starts from them: the finished train is not redone."""
    from benchmarks.reproduce import main as reproduce

    spec = tmp_path / "carry.json"
    spec.write_text(json.dumps(SPEC))
    monkeypatch.chdir(tmp_path)
    common = ["--spec", str(spec), "--results", str(tmp_path / "committed")]
    first = ["--runs", str(tmp_path / "first"), "--jobs", "1"]
    assert reproduce(["run", *common, *first, "--max-steps", "1"]) == 0
    assert reproduce(["carry", *common, "--runs", str(tmp_path / "first")]) == 0
    assert "carried 1 checkpoints" in capsys.readouterr().out
    assert reproduce(["run", *common, "--runs", str(tmp_path / "second"), "--jobs", "1"]) == 0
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


def test_a_needed_checkpoint_that_is_gone_is_skipped_and_the_rest_carried(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A finished train whose final checkpoint an earlier carry let go (its evaluations were
    done then) but a step needs again (its results were withdrawn): nothing to carry for
    it, and the half-trained run's checkpoint still goes."""
    first, results = _interrupted_first_machine(tmp_path), tmp_path / "results"
    steps = {s.id: s for s in first.load_steps()}
    first.final_checkpoint(steps[RARL]).unlink()
    assert "exported 1 steps, carried 1 checkpoints" in _carry(first, results, capsys)
    carried = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.pt"))
    assert carried == ["runs/Hopper-v5/rolah-seed0/checkpoints/iter-000001.pt"]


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
    # one step pending again: carry takes the replacement's checkpoint, slimmed, and its files
    sd.record_path(steps["cross/Hopper-v5/rarl/seed0/rolah"]).unlink()
    results = tmp_path / "results"
    _carry(sd, results, capsys)
    kept = results / "runs/Hopper-v5/rarl-seed0.replacement"
    assert sorted(p.name for p in kept.rglob("*") if p.is_file()) == [
        "config.json",
        "iter-000002.pt",
        "metrics.jsonl",
    ]
    assert not list((results / "runs/Hopper-v5/rarl-seed0").glob("checkpoints/*.pt"))
