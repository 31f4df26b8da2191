"""The report: Table 1 over runs (seeds) with the own-herd row, the herd gap, the figures
(the herd diagnostics from run dirs), and `rolah report` on a real run dir."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl import cli_report, cli_train
from worker.rl.config import TrainConfig
from worker.rl.report import (
    adversary_text,
    build_comparisons,
    build_herd_gap,
    build_report,
    build_table,
    comparisons_markdown,
    herd_gap_markdown,
    load_results,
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


SETTING = {"preset": "rarl-paper", "bodies": ["foot"], "force_bound": 5.0}


def with_herd(r: dict[str, Any], own: float, gap: float | None) -> dict[str, Any]:
    """`r` with a self-cross-validation row (normalized `own`) and a herd gap (raw `gap`,
    normalized by the reference 1000; None: not measured), as evaluate_checkpoint writes."""
    norm = r["normalization"]
    r["disturbances"]["own_herd"] = {
        "mean": own * 1000,
        "std": 10.0,
        "normalized_mean": own,
        "normalized_std": 0.01,
        "self": True,
        "force_bound": 5.0,
        **norm,
    }
    r["herd_gap"] = (
        {"value": None, "normalized": None, "reason": "needs the worst_adversary test"}
        if gap is None
        else {"value": gap, "normalized": gap / 1000, "seeds": 10, "herd_size": 4}
    )
    r["adversary"], r["force_bound"], r["bodies"] = SETTING, 5.0, ["foot"]
    return r


def write_run(run: Path, method: str, seed: int, spreads: list[float]) -> None:
    """A run directory's metrics.jsonl with the herd diagnostics per iteration."""
    (run / "checkpoints").mkdir(parents=True)
    lines = []
    for i, spread in enumerate(spreads, start=1):
        herd = {
            "spread": spread,
            "near_min": 1 + i % 3,
            "near_min_epsilon": 0.05,
            "rank_correlation": 0.5 if method == "rolah" else None,
            "same_worst_k": i % 2 == 0 if method == "rolah" else None,
            "worst_k_overlap": 1.0 if i % 2 == 0 else 0.5,
        }
        record = {
            "iteration": i,
            "adversary_returns": [1.0, 2.0, 3.0, 4.0],
            "adversary_return_errors": [0.5 * i] * 4,
            "herd": herd,
        }
        lines.append(json.dumps(record))
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")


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
    assert len(rows) == 10  # per env: 3 disturbances and the 2 grid rows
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
    assert len(tests) == 15  # 5 rows (3 disturbances, 2 grid rows) x 3 other methods
    assert all(t["family"] == 10 for t in tests.values())  # rap (one run) is not tested
    far, near, alone = (tests[("none", m)] for m in ("none", "rarl", "rap"))
    assert far["significant"] is True and far["label"].startswith("significant (p_adj = ")
    assert near["significant"] is False and near["label"].startswith("not significant")
    assert alone["label"] == "n = 1: not tested" and alone["p"] is None
    assert far["diff"] == pytest.approx(0.61) and far["p_adj"] >= far["p"]
    lines = comparisons_markdown(comparisons)
    assert len(lines) == 15
    assert far["diff_lower"] <= far["diff"] <= far["diff_upper"]
    assert near["diff_lower"] < 0 < near["diff_upper"] and alone["diff_lower"] is None
    interval = f"[{near['diff_lower']:+.3f}, {near['diff_upper']:+.3f}]"
    start = f"- Hopper, No disturbance: ROLAH minus RARL (1 adv) +0.033 {interval} (t = "
    assert any(ln.startswith(start) and "not significant (p_adj = " in ln for ln in lines)
    untested = "- Hopper, No disturbance: ROLAH minus RAP (population adv) +0.410 (n = 1"
    assert any(ln.startswith(untested) for ln in lines)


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
    assert saved["version"] == 6 and saved["normalization"].startswith("normalized by")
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
    # the header records the run's adversary setting beside the bound each test used
    header = json.loads((evaluation / "results.json").read_text())
    setting = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert header["adversary"] == setting.adversary_setting()
    assert (
        header["adversary"]["preset"] == setting.adversary and header["force_bound_from"] == "run"
    )
    bound = setting.force_bound
    assert header["force_bound"] == bound and header["bodies"] == header["adversary"]["bodies"]
    assert header["force_bounds"] == {
        "random_adversary": bound,
        "worst_adversary": bound,
        "own_herd": bound,
    }
    first_report = json.loads((first / "report.json").read_text())
    assert first_report["runs"][0]["adversary"] == header["adversary"]
    assert first_report["runs"][0]["run_dir"] == "../run"
    assert first_report["herd_diagnostics"] == []  # rarl: a herd of one, nothing to spread
    assert "herd_gap.png" in first_report["figures"]
    second = tmp_path / "second"
    assert cli_report.main([str(evaluation), str(evaluation), "--out", str(second)]) == 0
    report = json.loads((second / "report.json").read_text())
    assert not (second / "evaluations").exists()  # reused, not evaluated again
    rows = {r["row"]: r["cells"]["rarl"] for r in report["table"]["rows"]}
    assert set(rows) == {"none", "random_adversary", "worst_adversary", "own_herd"} | {
        "grid_mean",
        "grid_p10",
    }
    assert rows["none"]["n"] == 2 and rows["none"]["std"] == 0.0
    assert rows["grid_mean"]["n"] == 2 and rows["grid_mean"]["std"] == 0.0


def test_the_table_has_a_self_cross_validation_row() -> None:
    results = [with_herd(fake_results("rolah", s, 0.8), 0.5 + 0.1 * s, 20.0) for s in range(2)]
    results.append(with_herd(fake_results("rap", 0, 0.7), 0.3, -5.0))
    results.append(fake_results("none", 0, 0.4))  # no herd: no own_herd row
    table = build_table(results)
    rows = {r["row"]: r for r in table["rows"]}
    assert list(rows) == [
        *("none", "action_noise", "worst_adversary", "own_herd", "grid_mean", "grid_p10")
    ]
    own = rows["own_herd"]
    assert own["label"] == "Self-cross-validation: worst of its own herd"
    assert own["cells"]["none"] is None and own["cells"]["rap"]["n"] == 1
    assert own["cells"]["rolah"]["mean"] == pytest.approx(0.55)
    assert own["cells"]["rolah"]["lower"] == pytest.approx(0.55 - 12.706205 * 0.05, abs=1e-5)
    md = table_markdown(table)
    line = next(ln for ln in md.splitlines() if "Self-cross-validation" in ln)
    assert line.startswith("| Hopper (Self-cross-validation: worst of its own herd) | - | ")
    assert "0.550 [-0.085, 1.185] (n=2); raw 550.0" in line
    tests = build_comparisons(table)["tests"]
    assert any(t["row"] == "own_herd" and t["method"] == "rap" for t in tests)


def with_raw_grid(r: dict[str, Any], raw: list[list[float | None]]) -> dict[str, Any]:
    """`r` with raw grid returns and the normalized cells they give (reference 1000; None:
    a cell with no return)."""
    r["grid"]["returns"] = raw
    r["grid"]["normalized"] = [[None if v is None else v / 1000 for v in row] for row in raw]
    return r


def test_the_grid_rows_are_each_runs_cell_mean_and_10th_percentile_over_seeds() -> None:
    grids: dict[int, list[list[float | None]]] = {
        0: [[900.0, 450.0], [900.0, None], [100.0, 900.0]],
        1: [[700.0, 700.0]] * 3,
    }
    results = [fake_results("none", 0, 0.4)]  # first, and with no own_herd row
    results += [
        with_raw_grid(with_herd(fake_results("rolah", s, 0.8), 0.5, 1.0), g)
        for s, g in grids.items()
    ]
    table = build_table(results)
    rows = {r["row"]: r for r in table["rows"]}
    assert list(rows)[-3:] == ["own_herd", "grid_mean", "grid_p10"]
    assert rows["grid_mean"]["label"] == "Mass x friction grid, mean of the cells"
    mean, p10 = rows["grid_mean"]["cells"]["rolah"], rows["grid_p10"]["cells"]["rolah"]
    # seed 0's five defined cells: mean 650; 10th percentile of sorted (100, 450, 900, 900,
    # 900) at rank 0.4: 100 + 0.4 x 350 = 240; seed 1: 700 for both
    assert mean["raw_values"] == pytest.approx([650.0, 700.0])
    assert mean["values"] == pytest.approx([0.65, 0.70]) and mean["n"] == 2
    assert mean["lower"] == pytest.approx(0.675 - 12.706205 * 0.025, abs=1e-5)
    assert p10["raw_values"] == pytest.approx([240.0, 700.0])
    assert p10["values"] == pytest.approx([0.24, 0.70])
    single = rows["grid_mean"]["cells"]["none"]  # (4.5 x 0.4 + 0.1) / 6, no raw returns
    assert single["values"] == pytest.approx([0.19 / 0.6]) and "raw" not in single
    assert "within_run_std" not in single  # one value per run: no spread to show
    assert "| Hopper (Mass x friction grid, mean of the cells) | 0.317 (n=1) † | " in (
        table_markdown(table)
    )
    tests = {(t["row"], t["method"]) for t in build_comparisons(table)["tests"]}
    assert {("grid_mean", "none"), ("grid_p10", "none")} <= tests


def test_the_herd_gap_is_mean_and_interval_over_seeds_per_method() -> None:
    results = [with_herd(fake_results("rolah", s, 0.8), 0.5, g) for s, g in enumerate((10, 30, 50))]
    results.append(with_herd(fake_results("rolah-all", 0, 0.7), 0.3, -40.0))
    results.append(with_herd(fake_results("rap", 0, 0.7), 0.3, None))
    gap = build_herd_gap(results)
    (row,) = gap["rows"]
    cells = row["cells"]
    rolah = cells["rolah"]
    # normalized 0.01, 0.03, 0.05: mean 0.03, s = 0.02, half-width t_{0.975,2} 0.02 / sqrt(3)
    half = 4.302653 * 0.02 / 3**0.5
    assert rolah["of"] == "normalized" and rolah["n"] == 3 and rolah["interval"] == "student-t"
    assert rolah["mean"] == pytest.approx(0.03)
    assert (rolah["lower"], rolah["upper"]) == pytest.approx((0.03 - half, 0.03 + half))
    assert rolah["raw"]["mean"] == pytest.approx(30.0) and rolah["raw_values"] == [10, 30, 50]
    assert cells["rap"] is None and cells["rolah-all"]["lower"] is None
    assert row["missing"] == [
        {"method": "rap", "train_seed": 0, "reason": "needs the worst_adversary test"}
    ]
    md = "\n".join(herd_gap_markdown(gap))
    assert "| Env | RAP (population adv) | ROLAH | ROLAH-all |" in md
    raw_half = 1000 * half
    assert f"0.030 [{0.03 - half:.3f}, {0.03 + half:.3f}] (n=3); raw 30.0 " in md
    assert f"raw 30.0 [{30 - raw_half:.1f}, {30 + raw_half:.1f}]" in md
    assert "-0.040 (n=1) †; raw -40.0" in md
    assert (
        "- Hopper, RAP (population adv) seed 0: no herd gap (needs the worst_adversary test)" in md
    )


def test_report_plots_the_herd_gap_and_the_diagnostics_from_run_dirs(tmp_path: Path) -> None:
    results = []
    for method, seed, spreads in (
        ("rolah", 0, [0.3, 0.2, 0.1]),
        ("rolah", 1, [0.5, 0.3, 0.2, 0.1]),
        ("rap", 0, [0.4, 0.4]),
    ):
        run = tmp_path / "runs" / f"{method}-{seed}"
        write_run(run, method, seed, spreads)
        r = with_herd(fake_results(method, seed, 0.8), 0.5, 10.0 * (seed + 1))
        r["checkpoint"] = str(run / "checkpoints" / "iter-000005.pt")
        path = tmp_path / "evals" / f"{method}-{seed}" / "results.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(r))
        results.append(load_results(path))
    assert results[0]["_run_dir"] == str(tmp_path / "runs" / "rolah-0")
    with open(tmp_path / "runs" / "rap-0" / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 3, "herd"')  # a run still writing its last line
    out = tmp_path / "report"
    report = build_report(results, str(out))
    assert report["version"] == 6
    assert report["figures"] == [
        "heatmaps.png",
        "histograms.png",
        "herd_gap.png",
        "herd_diagnostics.png",
    ]
    for png in ("herd_gap.png", "herd_diagnostics.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    diag = {d["column"]: d for d in report["herd_diagnostics"]}
    assert set(diag) == {"rap", "rolah"} and diag["rolah"]["m"] == [4]
    rolah = diag["rolah"]
    assert [run["iterations"] for run in rolah["runs"]] == [[1, 2, 3], [1, 2, 3, 4]]
    assert rolah["runs"][0]["run_dir"] == "../runs/rolah-0"
    # spread: each run's mean over iterations (0.2, 0.275), then the mean over runs
    assert rolah["summary"]["spread"]["mean"] == pytest.approx(0.2375)
    assert rolah["summary"]["spread"]["n"] == 2 and rolah["summary"]["spread"]["lower"] < 0.2
    assert rolah["summary"]["same_worst_k"]["values"] == pytest.approx([1 / 3, 0.5])
    assert diag["rap"]["summary"]["rank_correlation"] is None
    # noise ratio: error 0.5 i over the std of 1, 2, 3, 4 (sqrt(1.25)), mean over iterations
    ratios = [sum(0.5 * i for i in range(1, n + 1)) / n / 1.25**0.5 for n in (3, 4)]
    assert rolah["summary"]["noise_ratio"]["values"] == pytest.approx(ratios)
    md = (out / "report.md").read_text()
    assert "![herd gap](herd_gap.png)" in md and "![herd diagnostics](herd_diagnostics.png)" in md
    assert "| Hopper | ROLAH | 2 | 4 | 0.237 [" in md
    assert "rarl-paper: foot, 5 N (3 runs)" in md
    assert report["herd_gap"]["rows"][0]["cells"]["rolah"]["values"] == [0.01, 0.02]
    assert report["runs"][0]["adversary"] == SETTING and report["runs"][0]["herd_gap"] == 10.0


def test_a_report_without_run_dirs_or_gaps_has_neither_figure(tmp_path: Path) -> None:
    report = build_report([fake_results("rolah", 0, 0.8)], str(tmp_path))
    assert report["figures"] == ["heatmaps.png", "histograms.png"]
    assert report["herd_diagnostics"] == []
    md = (tmp_path / "report.md").read_text()
    assert "no herd gap (no herd_gap in the results)" in md and "herd_diagnostics.png" not in md


def test_rolah_report_trains_ten_worst_adversary_seeds_unless_told() -> None:
    parser = cli_report.build_parser()
    assert parser.parse_args(["run", "--out", "x"]).worst_adversary_seeds == 10
    assert (
        parser.parse_args(
            ["run", "--out", "x", "--worst-adversary-seeds", "2"]
        ).worst_adversary_seeds
        == 2
    )
    with pytest.raises(SystemExit):
        cli_report.main(["run", "--out", "x", "--worst-adversary-seeds", "-1"])


def test_the_runs_table_names_each_runs_adversary_and_an_overridden_bound() -> None:
    recorded = with_herd(fake_results("rolah", 0, 0.8), 0.5, 1.0)
    recorded["force_bound"] = 20.0  # evaluated with --force-bound 20
    assert adversary_text(recorded) == "rarl-paper: foot, 5 N (evaluated at 20 N)"
    old = fake_results("rolah", 1, 0.8)  # written before the header carried the setting
    old["config"] = TrainConfig(env_id="Hopper-v5", adversary="torso", max_force=10.0).to_dict()
    assert adversary_text(old) == "torso: torso, 10 N"
    assert adversary_text(fake_results("rolah", 2, 0.8)) == "not recorded"
