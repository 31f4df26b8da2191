"""The report: Table 1 over runs (seeds), the figures, and `rolah report` on a real run dir."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl import cli_report, cli_train
from worker.rl.report import build_report, build_table, table_markdown


def fake_results(method: str, seed: int, value: float, env: str = "Hopper-v5") -> dict[str, Any]:
    norm = {"normalization": "reference", "reference": 1000.0, "source": "test"}

    def entry(v: float, **kw: Any) -> dict[str, Any]:
        return {"mean": v * 1000, "std": 10.0, "normalized_mean": v, "normalized_std": 0.01,
                **norm, **kw}  # fmt: skip

    grid = {"mass": [0.5, 1.0], "friction": [0.5, 1.0, 1.5], "mass_body": None,
            "normalized": [[value, value / 2], [value, value], [0.1, value]], **norm}  # fmt: skip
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


def test_table_is_mean_and_std_over_a_methods_runs() -> None:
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
    assert cell["mean"] == pytest.approx(0.8) and cell["std"] == pytest.approx(0.1)
    assert cell["n"] == 2 and cell["std_over"] == "runs (seeds)"
    single = rows[("Hopper-v5", "worst_adversary")]["none"]
    assert single is not None and single["n"] == 1 and single["std"] == 0.01
    assert single["std_over"] == "adversary seeds"
    assert rows[("Walker2d-v5", "none")]["rolah"] is None
    md = table_markdown(table)
    assert "| Hopper (No disturbance) | 0.500 ± 0.010 (n=1) † | 0.800 ± 0.100 (n=2) |" in md
    assert "Action noise, std 0.1" in md


def test_report_writes_markdown_json_and_figures(tmp_path: Path) -> None:
    results = [fake_results("rolah", s, 0.8 + 0.05 * s) for s in range(2)]
    results += [fake_results("rarl", 0, 0.6), fake_results("none", 0, 0.3, env="Walker2d-v5")]
    report = build_report(results, str(tmp_path), command="rolah report a b --out x")
    md = (tmp_path / "report.md").read_text()
    assert "rolah report a b --out x" in md and "![heatmaps](heatmaps.png)" in md
    assert json.loads((tmp_path / "report.json").read_text())["table"] == report["table"]
    for png in ("heatmaps.png", "histograms.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"


def test_rolah_report_evaluates_a_run_dir_and_reuses_an_evaluation(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train = ["--method", "rarl", "--iterations", "1", "--batch-size", "200",
             "--adversary-batch-size", "100", "--hidden-sizes", "16,16", "--num-procs", "1",
             "--horizon", "100", "--out", str(run), "--no-progress"]  # fmt: skip
    assert cli_train.main(train) == 0
    flags = ["--grid", "mass=0.9:1.1:2,friction=1.0", "--episodes", "1", "--noise", "0",
             "--worst-adversary-seeds", "1", "--worst-adversary-iterations", "1",
             "--worst-adversary-batch-size", "100", "--no-progress"]  # fmt: skip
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
