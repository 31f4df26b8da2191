"""The worst adversary (Table 1): fresh adversaries trained against a frozen agent.

Each seed s builds an adversary as the run built its herd (GaussianMLPPolicy
with the run's hidden sizes and adversary dimension, a ValueMLP critic, the
run's optimizer via `make_optimizer`), torch-seeded with `seed + s`. All seeds
train together: each is one member of a herd, so one persistent collection
per iteration (`batch` env steps per seed, the engine running the herd as a
stacked forward) feeds every seed's update on -r, as the trainer's adversary
phase does. The agent never changes and acts with its mean action, the
action the evaluation scores. At the end, the agent's return under each
seed's final adversary is measured on `episodes` fresh episodes; the result
is the mean and std (ddof=0) over seeds of those per-seed means.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from worker.rl.checkpoint import build_policy
from worker.rl.evaluator import Evaluator, Normalization, Progress, summarize
from worker.rl.networks import GaussianMLPPolicy, ValueMLP
from worker.rl.optim import make_optimizer
from worker.rl.trainer import policy_batch, torch_threads
from worker.rl.trajectories import CollectRequest, HerdWeights, estimate_return

ENV_ID_OFFSET = 1_000_000
"""Persistent env ids of the adversaries' training envs (apart from any other)."""


class WorstAdversaryTrainer:
    """Trains `n_seeds` fresh adversaries against the evaluator's frozen agent."""

    def __init__(self, ev: Evaluator, n_seeds: int, batch_size: int) -> None:
        c = ev.config
        self.ev, self.config = ev, c
        self.seeds = [ev.spec.seed + s for s in range(n_seeds)]
        self.herd: list[GaussianMLPPolicy] = []
        self.values: list[ValueMLP] = []
        self.opts: list[Any] = []
        for seed in self.seeds:
            torch.manual_seed(seed)
            policy = build_policy(c, adversary=True)
            value = ValueMLP(policy.obs_dim, c.hidden_sizes)
            self.herd.append(policy)
            self.values.append(value)
            self.opts.append(make_optimizer(c.optimizer, policy, value, c, seed))
        self.e = c.envs_per_adversary
        self.n_steps = math.ceil(batch_size / self.e)
        self.curves: list[list[float]] = [[] for _ in self.seeds]

    def request(self) -> CollectRequest:
        m, e = len(self.herd), self.e
        return CollectRequest(
            adversary=np.arange(m).repeat(e),
            seed=self.ev.spec.seed,
            n_steps=self.n_steps,
            horizon=self.ev.horizon,
            deterministic=True,
            env_ids=ENV_ID_OFFSET + np.arange(m * e),
        )

    def weights(self) -> HerdWeights:
        agent = self.ev.agent
        return HerdWeights.pack(agent.normalizer, agent.policy, self.herd)

    def iteration(self) -> list[float]:
        """One collection, one update per seed; returns each seed's R-hat before its update."""
        c = self.config
        rollout = self.ev.engine.collect(self.request(), self.weights())
        estimates = []
        for s in range(len(self.herd)):
            cols = np.arange(s * self.e, (s + 1) * self.e)
            estimates.append(estimate_return(rollout, cols, self.ev.horizon))
            part = rollout.select(cols)
            assert part.adversary_actions is not None
            batch = policy_batch(
                part, part.adversary_actions, self.values[s], -1.0, c.gamma, c.gae_lambda
            )
            self.opts[s].update(batch)
            self.curves[s].append(estimates[-1])
        return estimates

    def final_returns(self) -> np.ndarray:
        """(seeds, episodes): the agent's returns under each seed's final adversary."""
        adversary = np.arange(len(self.herd)).repeat(self.ev.spec.episodes)
        return self.ev.per_group(self.ev.episodes(adversary, weights=self.weights()))


def run_worst_adversary(
    ev: Evaluator, norm: Normalization, progress: Progress, units: float
) -> dict[str, Any]:
    """Train, then measure; reports `units` of progress over the iterations and the final test."""
    s = ev.spec
    batch = s.worst_adversary_batch_size or ev.config.adversary_batch_size
    trainer = WorstAdversaryTrainer(ev, s.worst_adversary_seeds, batch)
    step = units / (s.worst_adversary_iterations + 1)
    for i in range(s.worst_adversary_iterations):
        with torch_threads(1):  # small updates on shared cores: one thread is fastest
            estimates = trainer.iteration()
        msg = f"worst adversary {i + 1}/{s.worst_adversary_iterations}: R {np.mean(estimates):.1f}"
        progress.report(msg, step)
    returns = trainer.final_returns()
    per_seed = returns.mean(axis=1)
    progress.report("worst adversary tested", step)
    out = summarize(per_seed, norm)
    out["seed_returns"] = out.pop("returns")
    return {
        **out,
        "std_over": "adversary seeds (each seed's mean over episodes)",
        "seeds": trainer.seeds,
        "iterations": s.worst_adversary_iterations,
        "batch_size": batch,
        "episode_returns": returns.tolist(),
        "worst_seed": int(np.argmin(per_seed)),
        "training_curves": trainer.curves,
        "force_bound": ev.force_bound,
        "optimizer": ev.config.optimizer,
    }
