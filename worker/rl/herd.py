"""How the five methods choose adversaries: the only place where they differ.

Each iteration of Algorithm 1 has an adversary phase (estimate R(theta, phi_i)
for the herd, update some adversaries) and an agent phase (re-estimate,
update the agent against some adversaries). A method is the pair of choices
`adversaries_to_update` and `adversaries_for_agent`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def select_worst_k(estimates: Sequence[float], k: int) -> list[int]:
    """I: every index whose estimate is no greater than the k-th smallest (I_{theta,Phi,k}).

    Ties at the k-th value are all included, so |I| can exceed k.
    """
    values = np.asarray(estimates, dtype=np.float64)
    if not 1 <= k <= len(values):
        raise ValueError(f"k must be in [1, {len(values)}], got {k}")
    if np.isnan(values).any():
        raise ValueError("estimates contain NaN")
    kth = np.sort(values)[k - 1]
    return [int(i) for i in np.flatnonzero(values <= kth)]


def adversaries_to_update(method: str, estimates: Sequence[float], k: int) -> list[int]:
    """Adversary phase: which adversaries take a policy-gradient step on -r.

    - none: no adversary.
    - rarl: its single adversary (alternating with the agent).
    - rap: every member of the population, each on its own rollouts.
    - rolah: the worst-k, on the very rollouts that estimated them.
    - rolah-all: every member (the ablation).
    """
    m = len(estimates)
    if method == "none" or m == 0:
        return []
    if method == "rolah":
        return select_worst_k(estimates, k)
    if method in ("rarl", "rap", "rolah-all"):
        return list(range(m))
    raise ValueError(f"unknown method {method!r}")


def adversaries_for_agent(method: str, estimates: Sequence[float], k: int) -> list[int]:
    """Agent phase: which adversaries' rollouts form the agent's batch.

    - none: [] (the agent trains undisturbed).
    - rarl: its single adversary.
    - rap: every member; the trainer draws the batch uniformly over them
      (each sample's adversary uniform over the population).
    - rolah, rolah-all: the worst-k of the re-estimated returns.
    """
    m = len(estimates)
    if method == "none" or m == 0:
        return []
    if method in ("rolah", "rolah-all"):
        return select_worst_k(estimates, k)
    if method in ("rarl", "rap"):
        return list(range(m))
    raise ValueError(f"unknown method {method!r}")


def rank_correlation(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Spearman's rho between two rankings of the herd (average ranks for ties); None if m < 2."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(x) < 2:
        return None
    rx, ry = _ranks(x), _ranks(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return None
    return float(((rx - rx.mean()) * (ry - ry.mean())).mean() / (sx * sy))


def _ranks(values: np.ndarray) -> np.ndarray:
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(len(values), dtype=np.float64)
    for v in np.unique(values):  # ties share their mean rank
        tied = values == v
        ranks[tied] = ranks[tied].mean()
    return ranks


NEAR_MIN = 0.05
"""epsilon of the herd diagnostics, relative: members within 5 % of |min R-hat| of the minimum."""


def herd_diagnostics(before: Sequence[float], after: Sequence[float], k: int) -> dict[str, Any]:
    """How well the herd's estimates separate its members, per iteration (docs/rl-core.md).

    - spread: std / |mean| of the agent-phase estimates (0: all equal);
    - near_min: members within NEAR_MIN * |min| of the minimum (many: worst-k is a coin toss);
    - rank_correlation: Spearman's rho between the adversary-phase and agent-phase rankings;
    - same_worst_k: whether both phases pick the same worst-k set, and their overlap (Jaccard).
    """
    if len(after) == 0:
        return {}
    values = np.asarray(after, np.float64)
    low = float(values.min())
    out: dict[str, Any] = {
        "spread": float(values.std() / abs(values.mean())) if values.mean() != 0 else None,
        "near_min": int((values <= low + NEAR_MIN * abs(low)).sum()),
        "near_min_epsilon": NEAR_MIN,
        "rank_correlation": None,
        "same_worst_k": None,
        "worst_k_overlap": None,
    }
    if len(before) == len(after) and len(after) >= 1:
        out["rank_correlation"] = rank_correlation(before, after)
        k = min(k, len(after))
        first, second = set(select_worst_k(before, k)), set(select_worst_k(after, k))
        out["same_worst_k"] = first == second
        out["worst_k_overlap"] = len(first & second) / len(first | second)
    return out
