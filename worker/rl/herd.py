"""How the five methods choose adversaries: the only place where they differ.

Each iteration of Algorithm 1 has an adversary phase (estimate R(theta, phi_i)
for the herd, update some adversaries) and an agent phase (re-estimate,
update the agent against some adversaries). A method is the pair of choices
`adversaries_to_update` and `adversaries_for_agent`.
"""

from __future__ import annotations

from collections.abc import Sequence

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
