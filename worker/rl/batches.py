"""From rollouts to the optimizers' batches: GAE per policy, baselines, member masks.

`policy_batch` turns a rollout's (T, E) trajectories into a flat `PolicyBatch`
for the policy that took the given actions (the agent on r, an adversary on
-r); `member_batch` keeps only the steps one herd member acted on (RAP's
shared batch, where members change at episode boundaries); the `aged_*`
variants also return each step's episode age, which rllab's linear baseline
(`trpo_preset="rllab"`) takes as a feature and is fit on (`fit_baseline`).
`torch_threads` runs a block with a given number of torch threads.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch

from worker.rl.advantages import compute_gae, discounted_sum
from worker.rl.estimators import step_ages
from worker.rl.networks import Critic, LinearFeatureBaseline
from worker.rl.optim import PolicyBatch
from worker.rl.trajectories import Rollout


def policy_batch(
    rollout: Rollout,
    actions: np.ndarray,
    value_fn: Critic,
    sign: float,
    gamma: float,
    lam: float,
) -> PolicyBatch:
    """GAE over a rollout's (T, E) trajectories for the policy that took `actions`.

    sign = +1 for the agent, -1 for an adversary (it is trained on -r). With a
    `LinearFeatureBaseline` (`trpo_preset="rllab"`) see `aged_batch`; it is not fit here.
    """
    return aged_batch(rollout, actions, value_fn, sign, gamma, lam)[0]


def aged_batch(
    rollout: Rollout,
    actions: np.ndarray,
    value_fn: Critic,
    sign: float,
    gamma: float,
    lam: float,
) -> tuple[PolicyBatch, np.ndarray]:
    """`policy_batch` and each row's episode age ((T * E,), `estimators.step_ages`).

    MLP critic: the returns are GAE's (advantages + values), a truncation at H and
    the cut at the collection's end both bootstrapped with V(s').

    Linear baseline (rllab's): values are its predictions at (s, age); as in rllab's
    sampler a path that reaches H ends there (value 0 after it: the time features
    carry the horizon), only the cut at the collection's end is bootstrapped, with
    the baseline at (s', age + 1); the returns (its regression targets) are the
    empirical discounted returns, the cut's bootstrap included.
    """
    assert rollout.obs is not None and rollout.rewards is not None
    assert rollout.terminated is not None and rollout.truncated is not None
    assert rollout.final_obs is not None
    T, E = rollout.rewards.shape
    obs = torch.from_numpy(rollout.normalized(rollout.obs))
    ages = step_ages(rollout)
    linear = isinstance(value_fn, LinearFeatureBaseline)
    values = _values(value_fn, obs, ages)
    next_values = np.zeros_like(values)
    next_values[:-1] = values[1:]
    if linear:
        ends_at_zero = rollout.terminated | rollout.truncated
        bootstrap = np.zeros_like(ends_at_zero)
        bootstrap[-1] = ~ends_at_zero[-1]
    else:
        ends_at_zero = rollout.terminated
        bootstrap = rollout.truncated & ~rollout.terminated
        bootstrap[-1] = ~rollout.terminated[-1]
    if bootstrap.any():
        final = torch.from_numpy(rollout.normalized(rollout.final_obs[bootstrap]))
        next_values[bootstrap] = _values(value_fn, final, ages[bootstrap] + 1)
    episode_end = rollout.terminated | rollout.truncated
    episode_end[-1] = True
    rewards = sign * rollout.rewards
    adv, ret = compute_gae(rewards, values, next_values, ends_at_zero, episode_end, gamma, lam)
    if linear:
        tail = np.where(bootstrap, gamma * next_values, 0.0)
        ret = discounted_sum(rewards + tail, gamma, episode_end).astype(np.float32)
    batch = PolicyBatch(
        obs=obs.reshape(T * E, -1),
        actions=torch.from_numpy(np.ascontiguousarray(actions, dtype=np.float32)).reshape(
            T * E, -1
        ),
        advantages=torch.from_numpy(np.ascontiguousarray(adv, dtype=np.float32)).reshape(-1),
        returns=torch.from_numpy(np.ascontiguousarray(ret, dtype=np.float32)).reshape(-1),
    )
    return batch, ages.reshape(-1)


def _values(value_fn: Critic, obs: torch.Tensor, ages: np.ndarray) -> np.ndarray:
    """The critic's values (float64) of states at their episode ages."""
    if isinstance(value_fn, LinearFeatureBaseline):
        return value_fn.predict(obs.numpy(), ages).reshape(ages.shape)
    with torch.no_grad():
        return value_fn(obs).numpy().astype(np.float64)


def member_batch(
    rollout: Rollout, member: int, value_fn: Critic, gamma: float, lam: float
) -> PolicyBatch:
    """A herd member's update batch from a shared RAP batch: the steps it acted on.

    GAE runs with the member's value function over every env that drew it, then
    keeps the member's steps. That equals GAE over the member's episodes alone
    because members change only where an episode ends (checked by the trainer):
    GAE's recursion stops at every episode end, and an episode's bootstrap value
    V(s') is taken with the same member's critic.
    """
    return aged_member_batch(rollout, member, value_fn, gamma, lam)[0]


def aged_member_batch(
    rollout: Rollout, member: int, value_fn: Critic, gamma: float, lam: float
) -> tuple[PolicyBatch, np.ndarray]:
    """`member_batch` and its rows' episode ages."""
    assert rollout.members is not None and rollout.adversary_actions is not None
    mine = rollout.members == member
    part = rollout.select(np.flatnonzero(mine.any(axis=0)))
    assert part.members is not None and part.adversary_actions is not None
    batch, ages = aged_batch(part, part.adversary_actions, value_fn, -1.0, gamma, lam)
    keep = np.flatnonzero((part.members == member).reshape(-1))
    return _rows(batch, keep), ages[keep]


def _rows(batch: PolicyBatch, idx: np.ndarray) -> PolicyBatch:
    rows = torch.from_numpy(idx)
    return PolicyBatch(*(t[rows] for t in batch))


def fit_baseline(value_fn: Critic, batch: PolicyBatch, ages: np.ndarray) -> None:
    """Fit a linear baseline to the batch's returns (rllab fits it with the batch, after the
    advantages took its old predictions); an MLP critic is the optimizer's to fit."""
    if isinstance(value_fn, LinearFeatureBaseline):
        value_fn.fit(batch.obs.numpy(), ages, batch.returns.numpy())


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with n torch threads (restored after)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def subsample(
    batch: PolicyBatch, ages: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[PolicyBatch, np.ndarray]:
    if n >= len(batch.obs):
        return batch, ages
    idx = np.sort(rng.choice(len(batch.obs), size=n, replace=False))
    return _rows(batch, idx), ages[idx]
