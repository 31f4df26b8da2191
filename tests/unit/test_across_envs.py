"""ROLAH against each method across envs: the stratified Welch test (worker/rl/stats.py),
its use over a report's table (worker/rl/across_envs.py) and its section of
docs/reproduction.md (benchmarks/paper_across.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from benchmarks.paper_across import across_section, paper_mean_difference
from benchmarks.paper_study import Study
from benchmarks.reproduction_report import PAPER
from worker.rl.across_envs import build_across_envs
from worker.rl.stats import holm, stratified_welch, t_quantile, welch_test
from worker.rl.study.spec import StudySpec

# -- the test -----------------------------------------------------------------------


def test_one_stratum_is_welchs_test_by_hand() -> None:
    a, b = [1.0, 2.0, 3.5], [0.5, 1.0, 1.2, 0.7]
    va, vb = float(np.var(a, ddof=1)) / 3, float(np.var(b, ddof=1)) / 4
    got = stratified_welch([(a, b)])
    assert got.diff == pytest.approx(np.mean(a) - np.mean(b))
    assert got.t == pytest.approx(got.diff / math.sqrt(va + vb))
    assert got.df == pytest.approx((va + vb) ** 2 / (va**2 / 2 + vb**2 / 3))
    assert got == welch_test(a, b)


def test_two_strata_by_hand() -> None:
    s1 = ([1.0, 2.0, 3.0], [0.0, 1.0])
    s2 = ([5.0, 5.5], [4.0, 6.0, 5.0])
    got = stratified_welch([s1, s2])
    # per sample s^2 / n: [1/3, 0.5/2, 0.125/2, 1/3]; the diffs 1.5 and 0.25
    v = [1.0 / 3.0, 0.25, 0.0625, 1.0 / 3.0]
    n = [3, 2, 2, 3]
    se = math.sqrt(sum(v) / 4.0)
    df = sum(v) ** 2 / sum(vi**2 / (ni - 1) for vi, ni in zip(v, n, strict=True))
    assert got.diff == pytest.approx((1.5 + 0.25) / 2)
    assert got.t == pytest.approx(got.diff / se)
    assert got.df == pytest.approx(df)
    half = t_quantile(0.975, df) * se
    assert (got.lower, got.upper) == pytest.approx((got.diff - half, got.diff + half))
    assert (got.n_a, got.n_b) == (5, 5)


def test_no_spread_and_too_few_values() -> None:
    flat = stratified_welch([([1.0, 1.0], [0.5, 0.5]), ([2.0, 2.0], [2.0, 2.0])])
    assert (flat.t, flat.p, flat.lower, flat.upper) == (math.inf, 0.0, 0.25, 0.25)
    with pytest.raises(ValueError, match="two values"):
        stratified_welch([([1.0, 2.0], [1.0, 2.0]), ([1.0], [1.0, 2.0])])
    with pytest.raises(ValueError, match="one stratum"):
        stratified_welch([])


SHAPES = [(3, 3, 0.05, 0.3), (2, 2, 0.2, 0.02), (2, 3, 0.1, 0.1)]
"""Per env (n ROLAH, n other, sd ROLAH, sd other): this study's seed counts, unequal spreads."""


def _draw(rng: np.random.Generator, shifts: list[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    return [
        (rng.normal(shift, sa, na), rng.normal(0.0, sb, nb))
        for shift, (na, nb, sa, sb) in zip(shifts, SHAPES, strict=True)
    ]


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_monte_carlo_estimate_level_and_coverage() -> None:
    """Against the quantity it estimates: the mean over envs of the true differences.
    The estimate is unbiased, the interval covers the truth at least 95 % of the time and
    the test at 5 % rejects a true null no more than 5 % of the time (Satterthwaite at
    these n is conservative), yet rejects a large true difference most of the time."""
    rng = np.random.default_rng(7)
    trials = 6000
    shifts = [0.1, -0.05, 0.2]
    truth = float(np.mean(shifts))
    diffs, covered, null_rejects, power = [], 0, 0, 0
    for _ in range(trials):
        r = stratified_welch(_draw(rng, shifts))
        diffs.append(r.diff)
        covered += r.lower <= truth <= r.upper
        null_rejects += stratified_welch(_draw(rng, [0.0, 0.0, 0.0])).p < 0.05
        power += stratified_welch(_draw(rng, [0.4, 0.4, 0.4])).p < 0.05
    se_rate = math.sqrt(0.05 * 0.95 / trials)
    assert abs(np.mean(diffs) - truth) < 4 * np.std(diffs) / math.sqrt(trials)
    assert covered / trials >= 0.95 - 3 * se_rate
    assert 0.01 < null_rejects / trials <= 0.05 + 3 * se_rate
    assert power / trials > 0.6


# -- over a report's table ----------------------------------------------------------


def _cell(values: list[float]) -> dict[str, Any]:
    return {"values": values, "n": len(values), "mean": float(np.mean(values))}


def _table() -> dict[str, Any]:
    """Two rows over three envs; HalfCheetah has one RARL seed (left out), RAP only Hopper."""
    rows = []
    for row, label in (("none", "No disturbance"), ("worst_adversary", "Worst adversary")):
        for env, rolah, rarl in (
            ("Hopper-v5", [1.0, 1.1, 0.9], [0.8, 0.85, 0.7]),
            ("Walker2d-v5", [0.9, 1.0], [0.95, 0.7]),
            ("HalfCheetah-v5", [0.6, 0.8], [0.5]),
        ):
            cells = {"rolah": _cell(rolah), "rarl": _cell(rarl), "rap": None}
            if env == "Hopper-v5":
                cells["rap"] = _cell([0.7, 0.75])
            if row == "worst_adversary":
                cells["rolah"] = _cell([v - 0.1 for v in rolah])
            rows.append({"env_id": env, "row": row, "label": label, "cells": cells})
    return {"columns": ["rarl", "rap", "rolah"], "rows": rows}


def test_an_env_enters_with_two_seeds_a_side_and_holm_runs_over_the_tests() -> None:
    across = build_across_envs(_table(), "rolah")
    assert across is not None
    tests = {(t["row"], t["method"]): t for t in across["tests"]}
    assert list(tests) == [
        ("none", "rarl"),
        ("none", "rap"),
        ("worst_adversary", "rarl"),
        ("worst_adversary", "rap"),
    ]
    rarl = tests[("none", "rarl")]
    assert [e["env_id"] for e in rarl["envs"]] == ["Hopper-v5", "Walker2d-v5"]
    assert rarl["left_out"] == [
        {"env_id": "HalfCheetah-v5", "n_reference": 2, "n_method": 1, "diff": pytest.approx(0.2)}
    ]
    want = stratified_welch([([1.0, 1.1, 0.9], [0.8, 0.85, 0.7]), ([0.9, 1.0], [0.95, 0.7])])
    assert (rarl["diff"], rarl["t"], rarl["df"], rarl["p"]) == pytest.approx(
        (want.diff, want.t, want.df, want.p)
    )
    # RAP has two seeds in Hopper only: an estimate, no test, and out of Holm's family
    rap = tests[("none", "rap")]
    assert rap["p"] is None and rap["p_adj"] is None and rap["diff"] == pytest.approx(1.0 - 0.725)
    assert "not tested (1 env(s)" in rap["label"]
    worst = tests[("worst_adversary", "rarl")]
    adjusted = holm([rarl["p"], worst["p"]])
    assert [rarl["p_adj"], worst["p_adj"]] == pytest.approx(adjusted)
    assert {t["family"] for t in across["tests"]} == {2}
    assert worst["diff"] == pytest.approx(rarl["diff"] - 0.1)


def test_one_env_or_no_reference_gives_nothing() -> None:
    table = _table()
    hopper = {**table, "rows": [r for r in table["rows"] if r["env_id"] == "Hopper-v5"]}
    assert build_across_envs(hopper, "rolah") is None
    assert build_across_envs({**table, "columns": ["rarl", "rap"]}, "rolah") is None


# -- the page's section ---------------------------------------------------------------


def _study(report: dict[str, Any] | None) -> Study:
    spec = StudySpec.from_dict(
        {"name": "t", "envs": ["Hopper-v5"], "methods": ["rolah"], "seeds": [0]}
    )
    return Study("t", Path("."), spec, Path("."), [], report=report)


def test_the_section_shows_each_test_and_the_papers_mean_difference() -> None:
    across = build_across_envs(_table(), "rolah")
    assert across is not None
    text = "\n".join(across_section(_study({"across_envs": across})))
    rarl = across["tests"][0]
    want = float(
        np.mean(
            [
                PAPER[e["env_id"]]["none"]["rolah"][0] - PAPER[e["env_id"]]["none"]["rarl"][0]
                for e in rarl["envs"]
            ]
        )
    )
    assert paper_mean_difference(rarl) == pytest.approx(want)
    line = next(x for x in text.splitlines() if x.startswith("| No disturbance | RARL"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2] == "Hopper (3, 3), Walker2d (2, 2)"
    assert cells[3] == f"{rarl['diff']:+.3f}"
    assert cells[4] == f"[{rarl['diff_lower']:+.3f}, {rarl['diff_upper']:+.3f}]"
    inside = rarl["diff_lower"] <= want <= rarl["diff_upper"]
    assert cells[6] == f"{want:+.2f} ({'inside' if inside else 'outside'})"
    assert cells[-1] == "HalfCheetah (2, 1)"
    assert "(2 tests, family-wise error 0.05" in text


def test_the_section_before_any_test_names_the_envs_ready() -> None:
    table = _table()
    for r in table["rows"]:
        if r["env_id"] != "Hopper-v5":
            r["cells"]["rarl"] = _cell([0.5])
    across = build_across_envs(table, "rolah")
    text = "\n".join(across_section(_study({"across_envs": across})))
    assert "No test yet" in text and "only Hopper-v5 has them" in text
    assert "|" not in text
    assert across_section(_study({})) == []
