"""The herd gap over training's tables (worker/rl/gap_curve.py) from results dicts: the last
point cut to the points' seeds, cells over seeds, the not-measured list."""

from __future__ import annotations

from typing import Any

import pytest

from worker.rl.gap_curve import build_gap_curve, gap_at_seeds, gap_curve_markdown

REFERENCE = 1000.0


def result(method: str, seed: int, iteration: int, own_min: float, seeds: list[float]):
    gap = own_min - min(seeds)
    return {
        "env_id": "Hopper-v5",
        "method": method,
        "optimizer": "trpo",
        "train_seed": seed,
        "iteration": iteration,
        "normalization": {"normalization": "reference", "reference": REFERENCE},
        "disturbances": {"worst_adversary": {"seed_returns": seeds}},
        "herd_gap": {"value": gap, "normalized": gap / REFERENCE, "own_herd_min": own_min},
    }


def test_the_last_point_is_cut_to_the_first_seeds() -> None:
    r = result("rolah", 0, 500, own_min=900.0, seeds=[950.0, 920.0, 700.0])
    assert r["herd_gap"]["value"] == 200.0  # over all 3 seeds: the third is strongest
    cut = gap_at_seeds(r, 2)
    assert cut is not None
    assert (cut["value"], cut["normalized"], cut["seeds"]) == (-20.0, -0.02, 2)
    none: dict[str, Any] = {**r, "herd_gap": {"value": None}}
    assert gap_at_seeds(none, 2) is None


def test_cells_over_seeds_per_iteration_and_the_points_not_measured() -> None:
    points = [
        result("rolah", 0, 100, 800.0, [700.0, 750.0]),
        result("rolah", 1, 100, 820.0, [760.0, 780.0]),
        result("rarl", 0, 100, 600.0, [650.0, 640.0]),
    ]
    finals = [
        result("rolah", 0, 500, 900.0, [950.0, 920.0, 700.0]),
        result("rolah", 1, 500, 910.0, [900.0, 930.0, 600.0]),
        {**result("none", 0, 500, 0.0, [1.0]), "herd_gap": {"value": None}},
    ]
    lost = [
        {"env_id": "Hopper-v5", "method": "rarl", "train_seed": s, "iteration": i, "reason": "r"}
        for s in (0, 1)
        for i in (200, 100)
    ]
    curve = build_gap_curve(points, finals, 2, lost)
    assert curve["columns"] == ["rarl", "rolah"]  # none has no herd
    (row,) = curve["rows"]
    assert row["iterations"] == [100, 500]
    rolah = row["cells"]["rolah"]
    assert rolah["100"]["n"] == 2 and rolah["100"]["mean"] == pytest.approx((0.1 + 0.06) / 2)
    assert rolah["500"]["mean"] == pytest.approx((-0.02 + 0.01) / 2)  # 2 seeds of 3
    assert row["cells"]["rarl"]["100"]["n"] == 1 and row["cells"]["rarl"]["500"] is None
    md = "\n".join(gap_curve_markdown(curve))
    assert "| 100 | -0.040 (n=1) | 0.080 [" in md
    assert "| 500 | - | -0.005 [" in md
    assert "- Not measured (r): RARL (1 adv) seeds 0, 1 at 100, 200." in md
