"""benchmarks/bench_ranking.py's own arithmetic: the returns of the episodes a collection
completed (the truth and Monte Carlo at equal budget are built on it) and the overlap of
worst-k sets."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_ranking import K, episode_sums, overlap_summary, worst_k
from worker.rl.trajectories import Rollout


def _rollout(rewards: list[float], ends: list[int], truncated_at: int | None = None) -> Rollout:
    """One env from a reset: episodes ending (terminated) at the steps in `ends`."""
    T = len(rewards)
    terminated = np.zeros((T, 1), bool)
    terminated[ends, 0] = True
    truncated = np.zeros((T, 1), bool)
    if truncated_at is not None:
        truncated[truncated_at, 0] = True
    stops = sorted([*ends, *([] if truncated_at is None else [truncated_at])])
    lengths = list(np.diff([-1, *stops]))
    tail = T - 1 - stops[-1] if stops else T
    return Rollout(
        adversary=np.zeros(1, np.int64),
        episode_returns=[[0.0] * len(lengths)],
        episode_lengths=[[int(n) for n in lengths]],
        partial_returns=np.zeros(1),
        partial_lengths=np.array([tail]),
        rewards=np.asarray(rewards, float)[:, None],
        terminated=terminated,
        truncated=truncated,
    )


def test_episode_sums_leave_out_the_cut_episode_and_discount_by_age() -> None:
    r = _rollout([1, 2, 3, 4, 5, 6, 7, 8], ends=[2, 5])  # episodes 0-2, 3-5; 6-7 cut
    assert episode_sums(r, 1.0) == [[6.0, 15.0]]
    assert episode_sums(r, 0.5) == [[pytest.approx(1 + 1 + 0.75), pytest.approx(4 + 2.5 + 1.5)]]
    # an episode truncated at the horizon counts as completed; a window with no end, none
    assert episode_sums(_rollout([1, 1, 1, 9], ends=[], truncated_at=2), 1.0) == [[3.0]]
    assert episode_sums(_rollout([1, 1, 1], ends=[]), 1.0) == [[]]


def test_overlap_against_the_truth_and_its_interval() -> None:
    truths = {"t": {"worst_k": [0, 1, 2]}}
    windows = [{e: [0, 1, 2, 3, 4] for e in ("r_hat", "r_hat_discounted")}] * 2
    windows += [{e: [9, 1, 2, 0, 4] for e in ("r_hat", "r_hat_discounted")}] * 2
    for w in windows:
        w["mc_budget"] = w["mc_budget_discounted"] = [4, 3, 2, 1, 0]
    out = overlap_summary(windows, truths)
    assert worst_k([9, 1, 2, 0, 4]) == [1, 2, 3] and K == 3
    assert out["r_hat"]["t"]["mean"] == pytest.approx(2.5)
    assert out["r_hat"]["t"]["all_k"] == pytest.approx(0.5)
    lo, hi = out["r_hat"]["t"]["ci95"]
    assert lo < 2.5 < hi
    assert out["mc_budget"]["t"] == {"mean": 1.0, "ci95": [1.0, 1.0], "all_k": 0.0}
