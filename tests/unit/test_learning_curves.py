"""Learning curves over seeds (worker/rl/learning_curves.py): the per-iteration mean and
Student's t interval over the seeds that reached an iteration."""

from __future__ import annotations

import math

import pytest

from worker.rl.learning_curves import build_learning_curves, curve_over_seeds
from worker.rl.stats import t_quantile


def test_each_iteration_is_the_mean_and_t_interval_of_the_seeds_there() -> None:
    runs = [{1: 10.0, 2: 20.0, 3: 30.0}, {1: 14.0, 2: 22.0}, {1: 12.0, 2: float("nan")}]
    c = curve_over_seeds(runs)
    assert c["iterations"] == [1, 2, 3]
    assert c["n"] == [3, 2, 1]  # the NaN and the missing iteration do not count
    assert c["mean"][:2] == pytest.approx([12.0, 21.0])
    half = t_quantile(0.975, 2) * 2.0 / math.sqrt(3)  # sample std of 10, 14, 12 is 2
    assert (c["lower"][0], c["upper"][0]) == pytest.approx((12.0 - half, 12.0 + half))
    assert (c["lower"][2], c["upper"][2], c["mean"][2]) == (None, None, 30.0)


def test_groups_take_each_metric_where_the_runs_record_it() -> None:
    records = [
        [{"iteration": 1, "undisturbed_return": 5.0, "worst_k_mean": None}],
        [{"iteration": 1, "undisturbed_return": 7.0, "worst_k_mean": None}],
    ]
    (entry,) = build_learning_curves(
        [{"env_id": "Hopper-v5", "column": "rarl", "label": "RARL", "records": records}]
    )
    assert entry["runs"] == 2 and set(entry["curves"]) == {"undisturbed_return"}
    assert entry["curves"]["undisturbed_return"]["mean"] == [6.0]
