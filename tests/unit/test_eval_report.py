"""The report: Table 1 over runs (seeds), the figures, and `rolah report` on a real run dir."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl import cli_report, cli_train
from worker.rl.report import (
    build_comparisons,
    build_report,
    build_table,
    comparisons_markdown,
    normalization_heading,
    table_markdown,
)


def fake_results(method: str, seed: int, value: float, env: str = "Hopper-v5") -> dict[str, Any]:
    norm = {"normalization": "reference", "reference": 1000.0, "source": "test"}

    def entry(v: float, **kw: Any) -> dict[str, Any]:
        return {
            "mean": v * 1000,
            "std": 10.0,
            "normalized_mean": v,
            "normalized_std": 0.01,
            **norm,
            **kw,
        }

    grid = {
        "mass": [0.5, 1.0],
        "friction": [0.5, 1.0, 1.5],
        "mass_body": None,
        "normalized": [[value, value / 2], [value, value], [0.1, value]],
        **norm,
    }
    return {
        "format": "rolah-evaluation",
        "env_id": env,
        "method": method,
        "optimizer": "trpo",
        "train_seed": seed,
        "iteration": 5,
        "normalization": norm,
        "spec": {},
        "disturbances": {
            "none": entry(value),
            "action_noise": entry(value - 0.1, noise_std=0.1),
            "worst_adversary": entry(value - 0.3, std_over="adversary seeds"),
        },
        "grid": grid,
    }


def test_table_is_mean_and_interval_over_a_methods_runs() -> None:
    results = [
        fake_results("rolah", 0, 0.9),
        fake_results("rolah", 1, 0.7),
        fake_results("none", 0, 0.5),
        fake_results("none", 0, 0.4, env="Walker2d-v5"),
    ]
    table = build_table(results)
    assert table["columns"] == ["none", "rolah"]  # the paper's column order
    assert table["labels"] == ["Baseline (0 adv)", "ROLAH"]
    rows = {(r["env_id"], r["row"]): r["cells"] for r in table["rows"]}
    assert len(rows) == 6
    cell = rows[("Hopper-v5", "none")]["rolah"]
    assert cell is not None
    # mean 0.8, s = 0.1414 (ddof 1), half-width t_{0.975,1} s / sqrt(2) = 12.7062 x 0.1
    assert cell["mean"] == pytest.approx(0.8) and cell["std"] == pytest.approx(0.2**0.5 / 10**0.5)
    assert cell["lower"] == pytest.approx(0.8 - 1.270620, abs=1e-6)
    assert cell["upper"] == pytest.approx(0.8 + 1.270620, abs=1e-6)
    assert cell["n"] == 2 and cell["interval"] == "student-t" and cell["level"] == 0.95
    assert cell["std_over"] == "runs (seeds)" and cell["raw_values"] == [900.0, 700.0]
    assert cell["raw"]["mean"] == pytest.approx(800.0)
    assert cell["raw"]["lower"] == pytest.approx(800 - 1270.620, abs=1e-3)
    single = rows[("Hopper-v5", "worst_adversary")]["none"]
    assert single is not None and single["n"] == 1 and single["lower"] is None
    assert single["within_run_std"] == 0.01 and single["std_over"] == "adversary seeds"
    assert rows[("Walker2d-v5", "none")]["rolah"] is None
    md = table_markdown(table)
    row = "| Hopper (No disturbance) | 0.500 ± 0.010 (n=1) †; raw 500.0 | "
    assert row + "0.800 [-0.471, 2.071] (n=2); raw 800.0 |" in md
    assert "Action noise, std 0.1" in md


def test_comparisons_test_rolah_against_each_method_with_holm() -> None:
    results = [fake_results("rolah", s, v) for s, v in enumerate((0.90, 0.91, 0.92))]
    results += [fake_results("none", s, v) for s, v in enumerate((0.30, 0.31, 0.29))]
    results += [fake_results("rarl", s, v) for s, v in enumerate((0.95, 0.80, 0.88))]
    results += [fake_results("rap", 0, 0.5)]
    comparisons = build_comparisons(build_table(results))
    assert comparisons["reference"] == "rolah" and "Holm" in comparisons["correction"]
    tests = {(t["row"], t["method"]): t for t in comparisons["tests"]}
    assert len(tests) == 9  # 3 rows x 3 other methods, every one listed
    assert all(t["family"] == 6 for t in tests.values())  # rap (one run) is not tested
    far, near, alone = (tests[("none", m)] for m in ("none", "rarl", "rap"))
    assert far["significant"] is True and far["label"].startswith("significant (p_adj = ")
    assert near["significant"] is False and near["label"].startswith("not significant")
    assert alone["label"] == "n = 1: not tested" and alone["p"] is None
    assert far["diff"] == pytest.approx(0.61) and far["p_adj"] >= far["p"]
    lines = comparisons_markdown(comparisons)
    assert len(lines) == 9
    start = "- Hopper, No disturbance: ROLAH minus RARL (1 adv) +0.033 (t = "
    assert any(ln.startswith(start) and "not significant (p_adj = " in ln for ln in lines)


def test_report_writes_markdown_json_and_figures(tmp_path: Path) -> None:
    results = [fake_results("rolah", s, 0.8 + 0.05 * s) for s in range(2)]
    results += [fake_results("rarl", 0, 0.6), fake_results("none", 0, 0.3, env="Walker2d-v5")]
    report = build_report(results, str(tmp_path), command="rolah report a b --out x")
    md = (tmp_path / "report.md").read_text()
    assert "rolah report a b --out x" in md and "![heatmaps](heatmaps.png)" in md
    heading = "## Table 1: return under disturbances, normalized by the per-env reference score"
    assert f"{heading} R_ref (Hopper-v5 R_ref = 1000.0; Walker2d-v5 R_ref = 1000.0; test)" in md
    assert "95 % Student t interval over seeds (df = n - 1)" in md
    assert "0.825 [0.507, 1.143] (n=2); raw 825.0" in md
    assert "ROLAH minus RARL (1 adv) +0.225 (n = 1: not tested)" in md
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["table"] == report["table"] and saved["comparisons"] == report["comparisons"]
    assert saved["version"] == 2 and saved["normalization"].startswith("normalized by")
    for png in ("heatmaps.png", "histograms.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"


def test_the_heading_names_a_nominal_normalization() -> None:
    r = fake_results("rolah", 0, 1.0)
    source = "the agent's undisturbed mean return"
    r["normalization"] = {"normalization": "nominal", "reference": 1234.5, "source": source}
    text = normalization_heading([r])
    assert text == "normalized by each agent's nominal return (the agent's undisturbed mean return)"


def test_rolah_report_evaluates_a_run_dir_and_reuses_an_evaluation(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train = [
        "--method",
        "rarl",
        "--iterations",
        "1",
        "--batch-size",
        "200",
        "--adversary-batch-size",
        "100",
        "--hidden-sizes",
        "16,16",
        "--num-procs",
        "1",
        "--horizon",
        "100",
        "--out",
        str(run),
        "--no-progress",
    ]
    assert cli_train.main(train) == 0
    flags = [
        "--grid",
        "mass=0.9:1.1:2,friction=1.0",
        "--episodes",
        "1",
        "--noise",
        "0",
        "--worst-adversary-seeds",
        "1",
        "--worst-adversary-iterations",
        "1",
        "--worst-adversary-batch-size",
        "100",
        "--no-progress",
    ]
    first = tmp_path / "first"
    assert cli_report.main([str(run), *flags, "--out", str(first)]) == 0
    evaluation = next((first / "evaluations").iterdir())
    assert (evaluation / "results.json").is_file() and (evaluation / "heatmap.png").is_file()
    second = tmp_path / "second"
    assert cli_report.main([str(evaluation), str(evaluation), "--out", str(second)]) == 0
    report = json.loads((second / "report.json").read_text())
    assert not (second / "evaluations").exists()  # reused, not evaluated again
    rows = {r["row"]: r["cells"]["rarl"] for r in report["table"]["rows"]}
    assert set(rows) == {"none", "random_adversary", "worst_adversary"}
    assert rows["none"]["n"] == 2 and rows["none"]["std"] == 0.0
