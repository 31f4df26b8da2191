"""`rolah study run` end to end with real runs: the report, a second run that redoes nothing,
an interrupted study that resumes (worker/rl/study/local.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl.cli_study import main as study_main
from worker.rl.study.local import StepError, StudyDir, run_study, write_study_report
from worker.rl.study.spec import StudySpec

pytestmark = pytest.mark.no_database  # files and processes only: one pass

ROOT = Path(__file__).resolve().parents[2]
SMOKE = json.loads((ROOT / "studies" / "smoke.json").read_text())
FAST: dict[str, Any] = {
    **SMOKE,
    "name": "fast",
    "train": {**SMOKE["train"], "iterations": 1},
    "evaluate": {
        "grid": "none",
        "episodes": 1,
        "noise": 0.0,
        "random_adversary": False,
        "worst_adversary_seeds": 0,
        "horizon": 50,
    },
    "cross_validation": {"evaluate": {"episodes": 1}},
}
"""smoke.json at its quickest: one iteration, no grid, no noise or adversary tests."""


def mtimes(out: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in (out / "steps").glob("*.json")}


def run_cli(spec: dict[str, Any], tmp_path: Path, out: Path, *extra: str) -> int:
    path = tmp_path / f"{spec['name']}.json"
    path.write_text(json.dumps(spec))
    return study_main(["run", str(path), "--out", str(out), "--no-progress", *extra])


def check_finished_study(out: Path, steps: int) -> None:
    assert len(list((out / "steps").glob("*.json"))) == steps
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["study"]["progress"]["done"] == steps
    assert report["table"]["columns"] == ["rarl", "rolah"]
    cells = [c for row in report["table"]["rows"] for c in row["cells"].values() if c]
    assert cells and all(c["n"] == 2 for c in cells)
    cross = report["cross_validation"]["table"]["rows"]
    assert {r["row"] for r in cross} == {"cross_herd:rarl", "cross_herd:rolah"}
    own = {r["row"]: r for r in report["table"]["rows"]}["own_herd"]["cells"]
    for row in cross:  # the diagonal: each method's agents against their own herds
        herd = row["row"].removeprefix("cross_herd:")
        other = "rolah" if herd == "rarl" else "rarl"
        assert row["cells"][herd] == own[herd] and row["cells"][herd]["n"] == 2
        assert row["cells"][other]["n"] == 2 and row["cells"][other] != own[other]
    tests = report["cross_validation"]["comparisons"]["tests"]
    assert sorted(t["row"] for t in tests) == ["cross_herd:rarl", "cross_herd:rolah"]
    md = (out / "report" / "report.md").read_text()
    assert "## Table 1" in md and "## Cross-validation" in md


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_fast_study_runs_and_a_second_run_redoes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "study"
    assert run_cli(FAST, tmp_path, out) == 0
    first = capsys.readouterr().out
    assert "12/12 steps done (12 run now, 0 already done); all done" in first
    check_finished_study(out, 12)
    before = mtimes(out)
    report_before = (out / "report" / "report.json").stat().st_mtime_ns
    assert run_cli(FAST, tmp_path, out) == 0
    assert "12/12 steps done (0 run now, 12 already done); all done" in capsys.readouterr().out
    assert mtimes(out) == before
    assert (out / "report" / "report.json").stat().st_mtime_ns == report_before
    assert study_main(["report", str(out)]) == 0  # regenerated from the directory alone
    assert "report of 4 evaluations" in capsys.readouterr().out


def test_a_train_from_scratch_drops_the_log_of_a_run_whose_checkpoints_were_lost(
    tmp_path: Path,
) -> None:
    """A run directory with a metrics.jsonl but no checkpoint (an export carries a
    replacement's log without its checkpoint): the train starts over, each iteration
    logged once, as the log of the same run again."""
    spec = StudySpec.from_dict({**FAST, "seeds": [0], "train": {**FAST["train"], "iterations": 2}})
    out = tmp_path / "study"
    run_study(spec, out, max_steps=1, progress=False)
    sd = StudyDir(out)
    train = next(s for s in sd.load_steps() if s.kind == "train")
    run = sd.run_dir(train.env_id, train.method, train.seed)
    first = (run / "metrics.jsonl").read_text().splitlines()
    for checkpoint in (run / "checkpoints").glob("*.pt"):
        checkpoint.unlink()
    sd.record_path(train).unlink()
    again = run_study(spec, out, max_steps=1, progress=False)
    assert again.ran == [train.id]
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["iteration"] for ln in lines] == [1, 2]
    logged = ("episode_return", "env_steps", "agent_steps")
    assert [[json.loads(ln)[k] for k in logged] for ln in lines] == [
        [json.loads(ln)[k] for k in logged] for ln in first
    ]


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_an_interrupted_study_resumes(tmp_path: Path) -> None:
    spec_dict = {
        **FAST,
        "seeds": [0],
        "train": {**FAST["train"], "iterations": 2, "checkpoint_interval": 1},
    }
    spec = StudySpec.from_dict(spec_dict)
    out = tmp_path / "study"
    first = run_study(spec, out, max_steps=1, progress=False)
    assert first.ran == ["train/Hopper-v5/rarl/seed0"] and len(first.pending) == 5
    sd = StudyDir(out)
    steps = {s.id: s for s in sd.load_steps()}
    rarl = steps["train/Hopper-v5/rarl/seed0"]
    assert sd.finished(rarl) and not sd.finished(steps["train/Hopper-v5/rolah/seed0"])
    assert write_study_report(out) is None  # no evaluation yet: progress only
    assert json.loads((out / "report" / "progress.json").read_text())["done"] == 1
    # a crash in the middle of rolah's training: its first checkpoint written, no record
    partial = run_study(spec, out, max_steps=1, progress=False)
    assert partial.ran == ["train/Hopper-v5/rolah/seed0"]
    rolah_dir = sd.run_dir("Hopper-v5", "rolah", 0)
    sd.record_path(steps["train/Hopper-v5/rolah/seed0"]).unlink()
    (rolah_dir / "checkpoints" / "iter-000002.pt").unlink()
    kept = (rolah_dir / "checkpoints" / "iter-000001.pt").stat().st_mtime_ns
    rarl_record = sd.record_path(rarl).stat().st_mtime_ns
    rest = run_study(spec, out, progress=False)
    assert rest.already == 1 and rest.ran[0] == "train/Hopper-v5/rolah/seed0"
    assert rest.done == rest.total == 6 and not rest.failed
    record = sd.record(steps["train/Hopper-v5/rolah/seed0"])
    assert record is not None and record["resumed_from_iteration"] == 1
    assert (rolah_dir / "checkpoints" / "iter-000001.pt").stat().st_mtime_ns == kept
    metrics = [
        json.loads(line) for line in (rolah_dir / "metrics.jsonl").read_text().split("\n") if line
    ]
    assert [m["iteration"] for m in metrics] == [1, 2]
    assert sd.record_path(rarl).stat().st_mtime_ns == rarl_record
    # another protocol in the same directory is refused, not mixed in
    other = StudySpec.from_dict({**spec_dict, "train": {**spec_dict["train"], "iterations": 3}})
    with pytest.raises(StepError, match="another protocol"):
        run_study(other, out, progress=False)


@pytest.mark.slow
def test_smoke_study_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """studies/smoke.json as shipped (grid, noise, random and worst adversaries), in
    subprocesses (--jobs 2), then a second run that redoes nothing."""
    out = tmp_path / "smoke"
    assert run_cli(SMOKE, tmp_path, out, "--jobs", "2") == 0
    assert "12/12 steps done (12 run now" in capsys.readouterr().out
    check_finished_study(out, 12)
    for name in ("heatmaps.png", "histograms.png", "herd_gap.png", "herd_diagnostics.png"):
        assert (out / "report" / name).is_file()
    before = mtimes(out)
    assert run_cli(SMOKE, tmp_path, out) == 0
    assert "(0 run now, 12 already done); all done" in capsys.readouterr().out
    assert mtimes(out) == before


def _walk_strings(data: Any) -> list[str]:
    if isinstance(data, dict):
        return [s for v in data.values() for s in _walk_strings(v)]
    if isinstance(data, list):
        return [s for v in data for s in _walk_strings(v)]
    return [data] if isinstance(data, str) else []


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_an_export_is_path_free_grows_step_by_step_and_reports_the_same(tmp_path: Path) -> None:
    spec = {**FAST, "seeds": [0, 1], "train": {**FAST["train"], "iterations": 2}}
    out, results = tmp_path / "study", tmp_path / "results"
    # --max-steps 3: two trains of seed 0 and one evaluation; --export after each
    assert run_cli(spec, tmp_path, out, "--max-steps", "3", "--export", str(results)) == 0
    assert len(list((results / "steps").glob("*.json"))) == 3
    assert run_cli(spec, tmp_path, out, "--export", str(results)) == 0
    assert study_main(["export", str(out), "--to", str(results)]) == 0  # nothing new
    assert len(list((results / "steps").glob("*.json"))) == 12
    files = [p for p in results.rglob("*") if p.is_file()]
    assert not [p for p in files if p.suffix == ".pt"], "no checkpoint in an export"
    for p in files:
        text = p.read_text()
        assert str(tmp_path) not in text, f"{p} names the machine's paths"
    evaluations = list(results.glob("evaluations/*/*/results.json"))
    assert len(evaluations) == 8
    for p in evaluations:
        data = json.loads(p.read_text())
        assert data["checkpoint"].startswith("runs/Hopper-v5/"), data["checkpoint"]
        assert not [s for s in _walk_strings(data) if s.startswith("/")]
    rep = write_study_report(results)
    assert rep is not None
    ours = json.loads((out / "report" / "report.json").read_text())
    keys = ("table", "comparisons", "herd_gap", "cross_validation", "learning_curves")
    for key in (*keys, "herd_diagnostics"):
        assert rep[key] == ours[key], key
    assert rep["learning_curves"] and rep["herd_diagnostics"]
    again = (results / "report" / "report.md").read_text()
    write_study_report(results)
    assert (results / "report" / "report.md").read_text() == again  # byte for byte


def test_reproduce_py_runs_a_study_exports_it_and_reports_from_the_export(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from benchmarks.reproduce import main as reproduce

    spec = tmp_path / "fast.json"
    spec.write_text(json.dumps({**FAST, "seeds": [0]}))
    monkeypatch.chdir(tmp_path)
    common = ["--spec", str(spec), "--results", str(tmp_path / "committed")]
    assert reproduce(["run", *common, "--runs", str(tmp_path / "runs"), "--jobs", "1"]) == 0
    assert (tmp_path / "runs" / "fast" / "steps.json").is_file()
    exported = tmp_path / "committed" / "fast"
    assert len(list((exported / "steps").glob("*.json"))) == 6
    assert not list(exported.rglob("*.pt"))
    assert reproduce(["report", *common]) == 0
    md = (exported / "report" / "report.md").read_text()
    assert "rolah study report committed/fast" in md and "## Table 1" in md


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_envs_and_seeds_run_a_part_and_the_rest_stays_pending(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--seeds 1 runs seed 1's steps only (the plan stays the whole study's), --kinds train
    the train steps, --methods rolah ROLAH's (its cross too); a later run without them does
    the rest and nothing twice; a value outside the spec names its flag."""
    out = tmp_path / "study"
    assert run_cli(FAST, tmp_path, out, "--seeds", "1") == 0
    assert "6/12 steps done (6 run now, 0 already done), 6 pending" in capsys.readouterr().out
    sd = StudyDir(out)
    steps = sd.load_steps()
    assert len(steps) == 12
    assert {s.seed for s in steps if sd.finished(s)} == {1}
    assert run_cli(FAST, tmp_path, out, "--kinds", "train") == 0  # seed 0's train steps only
    assert "8/12 steps done (2 run now, 6 already done), 4 pending" in capsys.readouterr().out
    assert {s.kind for s in steps if not sd.finished(s)} == {"evaluate", "cross"}
    assert run_cli(FAST, tmp_path, out, "--methods", "rolah") == 0
    assert "10/12 steps done (2 run now, 8 already done), 2 pending" in capsys.readouterr().out
    assert {(s.method, s.kind) for s in steps if not sd.finished(s)} == {
        ("rarl", "evaluate"),
        ("rarl", "cross"),
    }
    assert run_cli(FAST, tmp_path, out, "--envs", "Hopper-v5") == 0
    assert "12/12 steps done (2 run now, 10 already done); all done" in capsys.readouterr().out
    bad = [("--seeds", "7"), ("--seeds", "x"), ("--envs", "Ant-v5"), ("--kinds", "eval")]
    bad.append(("--methods", "ppo"))
    for flag, value in bad:
        with pytest.raises(SystemExit):
            run_cli(FAST, tmp_path, out, flag, value)
        assert flag in capsys.readouterr().err


READER = """
import json, pathlib, sys
path, stop = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
reads, bad = 0, []
while not stop.exists():
    try:
        keys = sorted(json.loads(path.read_text()))
    except (FileNotFoundError, ValueError) as e:
        keys = [type(e).__name__]
    reads += 1
    if "cross_validation" not in keys or "study" not in keys:
        bad.append(keys)
print(json.dumps({"reads": reads, "bad": bad[:3], "n_bad": len(bad)}))
"""
"""Reads report.json in a loop in its own process (no GIL shared with the writer) until a
stop file appears; prints how many reads and which were not a whole study report."""


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_a_reader_never_sees_a_half_regenerated_report(tmp_path: Path) -> None:
    """The service serves DIR/report/ while workers regenerate it: report.json is always a
    whole study report (build_report's first version of it, without the study's sections,
    stays in the staging directory; never a half-written file), and no staging directory
    is left behind, nor one a killed runner left."""
    import subprocess
    import sys

    out = tmp_path / "study"
    assert run_cli(FAST, tmp_path, out) == 0
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    )
    (out / f"report.{dead.stdout.strip()}.tmp").mkdir()  # a killed runner's staging left
    stop = tmp_path / "stop"
    reader = subprocess.Popen(
        [sys.executable, "-c", READER, str(out / "report" / "report.json"), str(stop)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(6):
            write_study_report(out)
    finally:
        stop.touch()
        seen = json.loads(reader.communicate(timeout=60)[0])
    assert seen["reads"] > 100
    assert seen["n_bad"] == 0, seen
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("report")) == ["report"]
