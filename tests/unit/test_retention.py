"""Retention: a run's return under a disturbance over its own undisturbed return, in every
evaluation's results (worker/rl/evaluation.py) and every table cell of the reports
(worker/rl/report.py), tested like the normalized returns, as a family of its own."""

from __future__ import annotations

from typing import Any

import pytest

from tests.unit.test_eval_report import fake_results, with_herd
from worker.rl.evaluation import add_retention
from worker.rl.report import (
    build_retention_comparisons,
    build_table,
    retention_of,
    table_markdown,
)


def test_each_disturbance_record_gets_its_return_over_the_undisturbed_mean() -> None:
    d: dict[str, Any] = {
        "none": {"mean": 2000.0},
        "action_noise": {"mean": 1500.0},
        "own_herd": {"mean": 500.0, "worst_return": 500.0},
        "worst_adversary": {"mean": 1800.0, "worst_return": 1200.0},
    }
    add_retention(d)
    assert "retention" not in d["none"]
    assert d["action_noise"]["retention"] == 0.75 and d["own_herd"]["retention"] == 0.25
    assert d["worst_adversary"]["retention"] == 0.9
    assert d["worst_adversary"]["worst_retention"] == 0.6
    dead: dict[str, Any] = {"none": {"mean": 0.0}, "action_noise": {"mean": -3.0}}
    add_retention(dead)
    assert dead["action_noise"]["retention"] is None  # no positive undisturbed return


def test_retention_is_the_stored_field_else_the_same_ratio_from_the_means() -> None:
    r = fake_results("rolah", 0, 0.8)  # none 800, worst adversary 500 (no stored field)
    assert retention_of(r, "worst_adversary") == pytest.approx(500 / 800)
    assert retention_of(r, "none") is None
    r["disturbances"]["worst_adversary"]["retention"] = 0.5
    assert retention_of(r, "worst_adversary") == 0.5
    del r["disturbances"]["worst_adversary"]["mean"]
    del r["disturbances"]["worst_adversary"]["retention"]
    assert retention_of(r, "worst_adversary") is None


def test_cells_carry_retention_over_seeds_and_the_markdown_a_retention_row() -> None:
    results = [with_herd(fake_results("rolah", s, v), 0.4, None) for s, v in enumerate((0.8, 1.0))]
    results += [fake_results("none", 0, 0.5)]
    table = build_table(results)
    rows = {r["row"]: r["cells"] for r in table["rows"]}
    kept = rows["worst_adversary"]["rolah"]["retention"]
    assert kept["values"] == pytest.approx([0.5 / 0.8, 0.7 / 1.0]) and kept["n"] == 2
    assert kept["lower"] < kept["mean"] < kept["upper"]
    assert rows["own_herd"]["rolah"]["retention"]["values"] == pytest.approx([0.5, 0.4])
    assert rows["worst_adversary"]["none"]["retention"]["values"] == pytest.approx([0.2 / 0.5])
    assert "retention" not in rows["none"]["rolah"]  # the undisturbed row keeps all of itself
    assert "retention" not in rows["grid_mean"]["rolah"]  # no raw grid returns here
    md = table_markdown(table).splitlines()
    at = md.index(next(ln for ln in md if ln.startswith("| Hopper (Worst adversary) |")))
    line = md[at + 1]
    assert line.startswith("| Hopper (Worst adversary: retention) | 0.400 (n=1) † | ")
    assert f"{kept['mean']:.3f} [{kept['lower']:.3f}, {kept['upper']:.3f}] (n=2)" in line


def test_retention_tests_are_welch_over_seeds_holm_over_the_env_s_retention_rows() -> None:
    results = [fake_results("rolah", s, v) for s, v in enumerate((0.8, 0.9, 1.0))]
    results += [fake_results("rarl", s, v) for s, v in enumerate((0.7, 0.75, 0.8))]
    comparisons = build_retention_comparisons(build_table(results))
    tests = {t["row"]: t for t in comparisons["tests"]}
    assert set(tests) == {"action_noise", "worst_adversary"}  # the grid has no raw cells
    assert all(t["family"] == 2 for t in tests.values())
    worst = tests["worst_adversary"]
    rolah = [0.5 / 0.8, 0.6 / 0.9, 0.7 / 1.0]
    rarl = [0.4 / 0.7, 0.45 / 0.75, 0.5 / 0.8]
    assert worst["diff"] == pytest.approx(sum(rolah) / 3 - sum(rarl) / 3)
    assert "retention" in comparisons["difference"]
