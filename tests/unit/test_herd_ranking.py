"""The herd's noise ratio of one iteration (worker/rl/report.py) and a run's means
(benchmarks/herd_ranking.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.herd_ranking import summarize
from worker.rl.report import herd_noise_ratio as noise_ratio


def test_noise_ratio_is_the_mean_error_over_the_herds_spread() -> None:
    record = {"adversary_returns": [1.0, 3.0, 5.0, 7.0], "adversary_return_errors": [1, 2, 3, 2]}
    assert noise_ratio(record) == pytest.approx(2.0 / 5**0.5)  # std of 1, 3, 5, 7 is sqrt(5)
    assert noise_ratio({**record, "adversary_return_errors": [1, None, 3, 2]}) is None
    assert noise_ratio({"adversary_returns": [], "adversary_return_errors": []}) is None
    assert noise_ratio({"adversary_returns": [2.0, 2.0], "adversary_return_errors": [1, 1]}) is None


def test_a_runs_means_skip_what_an_iteration_lacks(tmp_path: Path) -> None:
    herd = {"rank_correlation": 0.5, "same_worst_k": True, "near_min": 2, "spread": 0.1}
    records = [
        {
            "iteration": 1,
            "herd": herd,
            "adversary_returns": [0.0, 2.0],
            "adversary_return_errors": [1.0, 1.0],
        },
        {
            "iteration": 2,
            "herd": {**herd, "rank_correlation": None, "same_worst_k": False, "near_min": 4},
            "adversary_returns": [1.0, 2.0],  # no errors: no noise ratio this iteration
        },
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    out = summarize(tmp_path)
    assert out["iterations"] == 2 and out["rank_correlation"] == 0.5
    assert out["same_worst_k"] == 0.5 and out["near_min"] == 3.0
    assert out["noise_ratio"] == 1.0  # errors 1, std of 0 and 2 is 1; the second has none
