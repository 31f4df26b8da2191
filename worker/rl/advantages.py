"""Generalized advantage estimation (Schulman et al. 2016) on time-major arrays.

Arrays are (T, E): T steps of E environments stepped in parallel (a plain
(T,) array is one environment). Pure numpy, float64 inside, float32 out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def discounted_sum(
    x: ArrayLike, gamma: float, episode_end: ArrayLike | None = None
) -> NDArray[np.float64]:
    """y[t] = x[t] + gamma * y[t+1] along axis 0, not carried across an episode end.

    `episode_end[t]` True cuts the sum after step t (y[t] = x[t]); the last
    step always ends the sum.
    """
    xs = np.asarray(x, dtype=np.float64)
    ends = np.zeros(xs.shape, dtype=bool) if episode_end is None else np.asarray(episode_end)
    if ends.shape != xs.shape:
        raise ValueError(f"episode_end shape {ends.shape} != x shape {xs.shape}")
    carry = 1.0 - ends.astype(np.float64)
    out = np.empty_like(xs)
    acc = np.zeros(xs.shape[1:], dtype=np.float64)
    for t in range(xs.shape[0] - 1, -1, -1):
        acc = xs[t] + gamma * carry[t] * acc
        out[t] = acc
    return out


def compute_gae(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    terminated: ArrayLike,
    episode_end: ArrayLike,
    gamma: float,
    lam: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """GAE(gamma, lam) advantages and value targets (advantages + values).

    Args:
        rewards: r[t, e], the reward of step t in env e.
        values: V(s_t) of the state step t started from.
        next_values: V of the state after step t, for every step (for a step
            that is not an episode's last it equals values[t + 1]); used
            unless the step terminated, so a truncation (horizon, or the end
            of the collection) is bootstrapped.
        terminated: the step reached a terminal state: its next value is 0.
        episode_end: the episode ended at step t (terminated, truncated or cut
            at the end of the collection): the recursion does not carry across
            it. A terminated step counts as an end even if not marked.
        gamma: discount.
        lam: GAE lambda (1: discounted return minus value; 0: TD error).
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    nv = np.asarray(next_values, dtype=np.float64)
    term = np.asarray(terminated, dtype=bool)
    end = np.asarray(episode_end, dtype=bool)
    for name, arr in (("values", v), ("next_values", nv), ("terminated", term), ("ends", end)):
        if arr.shape != r.shape:
            raise ValueError(f"{name} shape {arr.shape} != rewards shape {r.shape}")
    delta = r + gamma * np.where(term, 0.0, nv) - v
    adv = discounted_sum(delta, gamma * lam, end | term)
    return adv.astype(np.float32), (adv + v).astype(np.float32)
