"""The held-out herds test (worker/rl/study/heldout.py) on cross-validation results as the
study writes them (the fields it reads of results.json)."""

from __future__ import annotations

from typing import Any

import pytest

from worker.rl.power import detectable_difference, t_power
from worker.rl.stats import holm, paired_test
from worker.rl.study.heldout import cross_scores, heldout_markdown, heldout_tests, pair_plan

ENV = "Hopper-v5"


def cross(method: str, seed: int, herd: str, value: float, env: str = ENV) -> dict[str, Any]:
    return {
        "env_id": env,
        "method": method,
        "optimizer": "trpo",
        "train_seed": seed,
        "disturbances": {"cross_herd": {"source_method": herd, "normalized_mean": value}},
    }


# agent -> herd -> per-seed value (seeds 0-2); ROLAH-all's herd met at seed 0 only
TABLE: dict[str, dict[str, list[float | None]]] = {
    "none": {"rarl": [0.9, 0.8, 1.0], "rap": [0.7, 0.95, 0.6], "rolah": [0.4, 0.5, 0.9]},
    "rarl": {"rap": [0.6, 0.7, 0.8], "rolah": [0.5, 0.6, 0.7]},
    "rap": {"rarl": [1.0, 0.9, 0.8], "rolah": [0.3, 0.4, 0.5]},
    "rolah": {"rarl": [1.1, 1.0, 1.05], "rap": [1.2, 0.9, 1.0], "rolah-all": [0.2, None, None]},
}


def results(table: dict[str, dict[str, list[float | None]]]) -> list[dict[str, Any]]:
    return [
        cross(agent, seed, herd, v)
        for agent, herds in table.items()
        for herd, values in herds.items()
        for seed, v in enumerate(values)
        if v is not None
    ]


def test_the_held_out_set_leaves_out_both_methods_and_a_herd_missing_at_a_shared_seed() -> None:
    scores = cross_scores(results(TABLE), ENV)
    # ROLAH-all's herd is no one's own here, but ROLAH met it at seed 0 only: left out
    assert pair_plan(scores, "none") == ([0, 1, 2], ["rarl", "rap"])
    assert pair_plan(scores, "rarl") == ([0, 1, 2], ["rap"])  # RARL's own herd left out
    assert pair_plan(scores, "rap") == ([0, 1, 2], ["rarl"])
    assert pair_plan(scores, "rolah-all") is None  # no ROLAH-all agent


def test_each_score_is_the_lowest_held_out_return_and_the_test_is_paired_over_seeds() -> None:
    out = heldout_tests(results(TABLE))
    tests = {t["method"]: t for t in out["tests"]}
    assert list(tests) == ["none", "rarl", "rap"]
    base = tests["none"]
    assert base["values"]["rolah"] == [1.1, 0.9, 1.0]  # min over RARL's and RAP's herds
    assert base["values"]["none"] == [0.7, 0.8, 0.6]  # ROLAH's own herd (0.4, ...) not used
    expected = paired_test([1.1, 0.9, 1.0], [0.7, 0.8, 0.6])
    assert base["p"] == pytest.approx(expected.p) and base["diff"] == pytest.approx(0.3)
    assert (base["diff_lower"], base["diff_upper"]) == (
        pytest.approx(expected.lower),
        pytest.approx(expected.upper),
    )
    ps = [tests[m]["p"] for m in ("none", "rarl", "rap")]
    assert [tests[m]["p_adj"] for m in ("none", "rarl", "rap")] == pytest.approx(holm(ps))
    assert {t["family"] for t in tests.values()} == {3}
    assert tests["rarl"]["row_label"] == "worst of the held-out herds (RAP)"


def test_one_seed_is_not_tested_and_envs_are_families_of_their_own() -> None:
    one = [cross("rolah", 0, "rarl", 1.0), cross("none", 0, "rarl", 0.5)]
    other_env = [
        cross(m, s, "rarl", v, "Walker2d-v5")
        for m, v in (("rolah", 1.0), ("none", 0.9))
        for s in (0, 1)
    ]
    out = heldout_tests(one + other_env)
    by_env = {t["env_id"]: t for t in out["tests"]}
    hopper, walker = by_env[ENV], by_env["Walker2d-v5"]
    assert hopper["p"] is None and hopper["label"] == "n = 1: not tested"
    assert hopper["diff"] == pytest.approx(0.5)
    assert walker["family"] == 1 and walker["p"] is not None  # no spread: degenerate, p 0
    assert "n = 1: not tested" in heldout_markdown(out)[0]


def test_each_test_plans_its_paired_test_from_the_spread_of_its_differences() -> None:
    tests = {t["method"]: t for t in heldout_tests(results(TABLE))["tests"]}
    base = tests["none"]  # differences 0.4, 0.1, 0.4
    assert base["sd_diff"] == pytest.approx(0.1732051, abs=1e-6)
    assert t_power(base["detectable_diff"], base["sd_diff"], 3, paired=True) == pytest.approx(
        0.8, abs=1e-4
    )
    assert base["detectable_diff_10"] == pytest.approx(
        detectable_difference(base["sd_diff"], 10, paired=True)
    )
    assert base["detectable_diff_10"] < base["detectable_diff"]
    one = heldout_tests([cross("rolah", 0, "rarl", 1.0), cross("none", 0, "rarl", 0.5)])
    assert one["tests"][0]["sd_diff"] is None and one["tests"][0]["detectable_diff"] is None
    line = next(x for x in heldout_markdown(heldout_tests(results(TABLE))) if "Baseline" in x)
    assert line.endswith(
        f"sd of the differences {base['sd_diff']:.3f}, the test finds "
        f"{base['detectable_diff']:.3f} 80 % of the time with these seeds, "
        f"{base['detectable_diff_10']:.3f} with 10"
    )
    assert "sd of the differences" not in heldout_markdown(one)[0]
