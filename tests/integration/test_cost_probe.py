"""benchmarks/cost_probe.py: the probe's cut of a study, its medians and ratios, and one real
probe of a tiny study (two envs, two methods, real training)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from benchmarks.cost_probe import main, probe_spec, summarize
from worker.rl.study.spec import StudySpec

pytestmark = pytest.mark.no_database  # files and processes only: one pass

ROOT = Path(__file__).resolve().parent.parent.parent


def test_the_probe_cuts_the_study_to_one_env_method_seed_0_and_n_iterations() -> None:
    spec = json.loads((ROOT / "studies" / "paper-table1.json").read_text())
    cut = probe_spec(spec, 4, "Walker2d-v5", "rolah")
    assert cut["envs"] == ["Walker2d-v5"] and cut["methods"] == ["rolah"] and cut["seeds"] == [0]
    assert cut["train"]["iterations"] == cut["train"]["checkpoint_interval"] == 4
    assert cut["train"]["batch_size"] == spec["train"]["batch_size"] == 4000
    assert cut["cross_validation"]["methods"] == [] and "herd_gap_curve" not in cut
    assert StudySpec.from_dict(cut).name == "paper-table1-cost-probe-Walker2d-v5-rolah"
    assert spec["train"]["iterations"] == 500 and spec["seeds"] == list(range(10))


def test_medians_leave_the_first_iteration_out_and_ratios_are_to_hopper() -> None:
    times = {
        "Hopper-v5": {"none": [9.0, 1.0, 2.0, 3.0], "rolah": [30.0, 10.0, 10.0, 12.0]},
        "Walker2d-v5": {"none": [5.0, 3.0, 3.0, 3.0], "rolah": [1.0, 15.0, 16.0, 14.0]},
        "HalfCheetah-v5": {"rap": [1.0, 2.0]},
    }
    out = summarize(times, 4, "cmd")
    assert out["median_iteration_s"]["Hopper-v5"] == {"none": 2.0, "rolah": 10.0}
    assert out["ratio_to_reference"]["Walker2d-v5"] == {"none": 1.5, "rolah": 1.5}
    assert out["ratio_to_reference"]["Hopper-v5"] == {"none": 1.0, "rolah": 1.0}
    assert out["ratio_to_reference"]["HalfCheetah-v5"] == {}  # no Hopper rap to divide by
    assert out["iteration_times_s"] == times and out["iterations"] == 4


def test_a_real_probe_of_a_tiny_study_times_every_env_and_method(tmp_path: Path) -> None:
    smoke = json.loads((ROOT / "studies" / "smoke.json").read_text())
    tiny: dict[str, Any] = {**smoke, "envs": ["Hopper-v5", "Walker2d-v5"]}  # RARL, ROLAH
    spec = tmp_path / "tiny.json"
    spec.write_text(json.dumps(tiny))
    out = tmp_path / "out"
    args = ["--spec", str(spec), "--iterations", "3", "--runs", str(tmp_path / "runs")]
    assert main([*args, "--out", str(out)]) == 0
    result = json.loads((out / "results.json").read_text())
    times = result["iteration_times_s"]
    assert set(times) == {"Hopper-v5", "Walker2d-v5"}
    assert all(len(t) == 3 and min(t) > 0 for by in times.values() for t in by.values())
    assert set(times["Walker2d-v5"]) == {"rarl", "rolah"}
    finished = sorted(p.name for p in (tmp_path / "runs").glob("*/study/steps/*.json"))
    assert len(finished) == 4 and all(name.startswith("train__") for name in finished)
    walker = result["ratio_to_reference"]["Walker2d-v5"]
    medians = result["median_iteration_s"]
    assert walker["rolah"] == pytest.approx(
        medians["Walker2d-v5"]["rolah"] / medians["Hopper-v5"]["rolah"]
    )
    assert result["command"].endswith(f"--spec {spec}")
    assert "| Walker2d-v5 | rolah |" in (out / "README.md").read_text()


def test_the_iterations_flag_is_checked(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--iterations", "1"])
    assert "--iterations: at least 2" in capsys.readouterr().err
