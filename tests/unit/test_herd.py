"""Worst-k selection and the five methods' choices, against hand-computed values."""

from __future__ import annotations

import math

import pytest

from worker.rl.herd import adversaries_for_agent, adversaries_to_update, select_worst_k


def test_worst_k_picks_the_k_lowest_estimates() -> None:
    estimates = [50.0, 10.0, 30.0, 20.0, 40.0]
    assert select_worst_k(estimates, 1) == [1]
    assert select_worst_k(estimates, 2) == [1, 3]
    assert select_worst_k(estimates, 3) == [1, 2, 3]
    assert select_worst_k(estimates, 5) == [0, 1, 2, 3, 4]


def test_worst_k_includes_every_tie_at_the_kth_value() -> None:
    # k-th smallest (k=2) is 20; both 20s are "no greater than" it.
    assert select_worst_k([20.0, 5.0, 20.0, 30.0], 2) == [0, 1, 2]
    assert select_worst_k([7.0, 7.0, 7.0], 1) == [0, 1, 2]


@pytest.mark.parametrize("k", [0, 4])
def test_worst_k_rejects_k_out_of_range(k: int) -> None:
    with pytest.raises(ValueError, match="k must be"):
        select_worst_k([1.0, 2.0, 3.0], k)


def test_worst_k_rejects_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        select_worst_k([1.0, math.nan], 1)


def test_methods_differ_only_in_selection() -> None:
    est = [3.0, 1.0, 2.0, 5.0]
    assert adversaries_to_update("none", [], 1) == []
    assert adversaries_to_update("rarl", [4.0], 1) == [0]
    assert adversaries_to_update("rap", est, 2) == [0, 1, 2, 3]
    assert adversaries_to_update("rolah", est, 2) == [1, 2]
    assert adversaries_to_update("rolah-all", est, 2) == [0, 1, 2, 3]
    assert adversaries_for_agent("none", [], 1) == []
    assert adversaries_for_agent("rarl", [4.0], 1) == [0]
    assert adversaries_for_agent("rap", est, 2) == [0, 1, 2, 3]
    assert adversaries_for_agent("rolah", est, 2) == [1, 2]
    assert adversaries_for_agent("rolah-all", est, 2) == [1, 2]
