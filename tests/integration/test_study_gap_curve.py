"""The herd gap over training with real runs: a study's `gap` steps at an earlier checkpoint,
one whose checkpoint was not kept, the carry, the report and the export
(worker/rl/study/local.py, carry.py, worker/rl/gap_curve.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers.configs import GAP_EVALUATE
from worker.rl.cli_study import main as study_main
from worker.rl.gap_curve import gap_at_seeds
from worker.rl.report import load_results
from worker.rl.run_dir import checkpoint_path
from worker.rl.study.carry import needed_checkpoints
from worker.rl.study.export import export_study
from worker.rl.study.local import StudyDir, run_study
from worker.rl.study.spec import StudySpec

pytestmark = pytest.mark.no_database  # files and processes only: one pass

ROOT = Path(__file__).resolve().parents[2]
SMOKE = json.loads((ROOT / "studies" / "smoke.json").read_text())
GAPS: dict[str, Any] = {
    **SMOKE,
    "name": "gaps",
    "evaluate": GAP_EVALUATE,
    "cross_validation": {"methods": []},
    "herd_gap_curve": {"iterations": [2], "evaluate": {"worst_adversary_seeds": 1}},
}
"""smoke.json's trains (3 iterations, a checkpoint each), its evaluation cut to the own herd
and the worst adversary, no cross-validation; a herd-gap point at iteration 2."""


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The trains, what a carry would keep then, rolah seed 1's checkpoint of iteration 2
    dropped (a sitting that did not keep it), then the rest of the study."""
    out = tmp_path_factory.mktemp("gaps") / "study"
    spec = StudySpec.from_dict(GAPS)
    trains = run_study(spec, out, progress=False, select=lambda s: s.kind == "train")
    sd = StudyDir(out)
    needed = needed_checkpoints(sd, sd.load_steps())
    lost = checkpoint_path(sd.run_dir("Hopper-v5", "rolah", 1), 2)
    lost.unlink()
    rest = run_study(spec, out, progress=False)
    return {"out": out, "sd": sd, "trains": trains, "needed": needed, "rest": rest}


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_carry_keeps_no_checkpoint_of_a_finished_train(study: dict[str, Any]) -> None:
    """Every train finished, its evaluations and herd-gap points pending: a carry then would
    keep none of their checkpoints (they run in this sitting, or not from these)."""
    assert len(study["trains"].ran) == 4
    assert study["needed"] == set()


def test_gap_points_measure_the_earlier_checkpoint_or_say_it_was_not_kept(
    study: dict[str, Any],
) -> None:
    sd: StudyDir = study["sd"]
    assert sorted(study["rest"].ran) == sorted(
        [f"evaluate/Hopper-v5/{m}/seed{s}" for m in ("rarl", "rolah") for s in (0, 1)]
        + [f"gap/Hopper-v5/{m}/seed{s}/iter2" for m in ("rarl", "rolah") for s in (0, 1)]
    )
    assert not study["rest"].failed
    gaps = {s.id: s for s in sd.load_steps() if s.kind == "gap"}
    lost = sd.record(gaps["gap/Hopper-v5/rolah/seed1/iter2"])
    assert lost is not None and lost["measured"] is False and "results" not in lost
    assert lost["reason"] == "the run's checkpoint of that iteration was not kept"
    for sid, step in gaps.items():
        record = sd.record(step)
        assert record is not None
        if sid.endswith("rolah/seed1/iter2"):
            continue
        assert record["measured"] is True and record["iteration"] == 2
        r = load_results(sd.root / record["results"])
        own, worst = r["disturbances"]["own_herd"], r["disturbances"]["worst_adversary"]
        assert r["iteration"] == 2 and own["source"] == str(
            checkpoint_path(sd.run_dir("Hopper-v5", step.method, step.seed), 2)
        )
        assert len(worst["seed_returns"]) == 1 and "grid" not in r["timing_s"]
        assert r["herd_gap"]["value"] == pytest.approx(own["worst_return"] - worst["worst_return"])


def test_the_report_has_the_gap_over_training_and_what_was_not_measured(
    study: dict[str, Any],
) -> None:
    out: Path = study["out"]
    report = json.loads((out / "report" / "report.json").read_text())
    curve = report["herd_gap_curve"]
    assert curve["seeds"] == 1 and curve["columns"] == ["rarl", "rolah"]
    (row,) = curve["rows"]
    assert row["iterations"] == [2, 3]
    cells = row["cells"]
    assert (cells["rarl"]["2"]["n"], cells["rolah"]["2"]["n"]) == (2, 1)
    for method in ("rarl", "rolah"):  # the last point: each evaluation cut to 1 seed
        finals = [
            load_results(p)
            for p in sorted(
                (out / "evaluations" / "Hopper-v5").glob(f"{method}-seed?/results.json")
            )
        ]
        cut = [gap_at_seeds(r, 1) for r in finals]
        want = [g["normalized"] for g in cut if g is not None]
        assert len(want) == 2 and cells[method]["3"]["mean"] == pytest.approx(np.mean(want))
        full = [r["herd_gap"]["normalized"] for r in finals]
        assert all(w <= f + 1e-12 for w, f in zip(want, full, strict=True))  # min of fewer
    assert row["missing"] == [
        {
            "env_id": "Hopper-v5",
            "method": "rolah",
            "train_seed": 1,
            "iteration": 2,
            "reason": "the run's checkpoint of that iteration was not kept",
        }
    ]
    assert "herd_gap_curve.png" in report["figures"]
    assert (out / "report" / "herd_gap_curve.png").stat().st_size > 10_000
    md = (out / "report" / "report.md").read_text()
    assert "## The herd gap over training" in md
    assert (
        "- Not measured (the run's checkpoint of that iteration was not kept): ROLAH seed 1 at 2."
        in md
    )


def test_an_export_carries_the_points_and_reports_the_same(
    study: dict[str, Any], tmp_path: Path
) -> None:
    export = tmp_path / "export"
    export_study(study["out"], export)
    assert study_main(["report", str(export)]) == 0
    here = json.loads((study["out"] / "report" / "report.json").read_text())["herd_gap_curve"]
    there = json.loads((export / "report" / "report.json").read_text())["herd_gap_curve"]
    assert there == here
