"""The worst adversary (Table 1): fresh adversaries trained against a frozen agent.

Each seed s builds an adversary as the run built its herd (GaussianMLPPolicy
with the run's hidden sizes and adversary dimension, a ValueMLP critic, the
run's optimizer via `make_optimizer`, with the default TRPO settings even for
a run trained with `trpo_preset rllab`), torch-seeded with `seed + s`. All seeds
train together: each is one member of a herd, so one persistent collection
per iteration (`batch` env steps per seed, the engine running the herd as a
stacked forward) feeds every seed's update on -r, as the trainer's adversary
phase does. The agent never changes and acts with its mean action, the
action the evaluation scores.

A seed trains as long as its curve (R-hat of the agent's return under it,
one value per iteration) still falls: `StopRule` stops it once the curve's
moving average has not reached a new low, by a margin, for `patience`
iterations, and never before `min_iterations` nor after `max_iterations`
(`should_stop`, a pure function of the curve). A stopped seed leaves the
collection; the others go on.

Then each seed's final adversary is scored twice on `episodes` fresh
episodes: with its mean action and sampling from its Gaussian. After
training the policy's std is often still near its initial 1, so the mean
action is a different (often weaker) adversary than the one optimized; the
lower of the two means is the seed's return (`scored_with` says which).
The result is the mean and std (ddof=0) over seeds of those per-seed
returns; `worst_return` (the strongest seed's) is the herd gap's reference.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from worker.rl.batches import policy_batch, torch_threads
from worker.rl.checkpoint import build_policy
from worker.rl.estimators import estimate_return
from worker.rl.eval_spec import EvalSpec
from worker.rl.evaluator import Evaluator, Normalization, Progress, score_adversaries, summarize
from worker.rl.networks import GaussianMLPPolicy, ValueMLP
from worker.rl.optim import make_optimizer
from worker.rl.trajectories import CollectRequest, HerdWeights

ENV_ID_OFFSET = 1_000_000
"""Persistent env ids of the adversaries' training envs (apart from any other)."""


@dataclass(frozen=True)
class StopRule:
    """When a worst adversary's training stops: its curve no longer falls, or the budget ends.

    The defaults are EvalSpec's worst_adversary_* options (`from_spec`), documented there.
    """

    max_iterations: int
    """The budget: no seed trains longer."""
    min_iterations: int
    """No seed stops before (an adversary may need a while before it finds a push)."""
    patience: int
    """Iterations without a new low of the smoothed curve before a seed stops; 0: never
    stop early (train max_iterations)."""
    window: int
    """The smoothed curve: the moving average of the last `window` iterations."""
    min_delta: float
    """A new low must undercut the previous one by this fraction of the curve's start
    (the smoothed value of the first window, about the agent's undisturbed return)."""

    @classmethod
    def from_spec(cls, spec: EvalSpec) -> StopRule:
        return cls(
            max_iterations=spec.worst_adversary_iterations,
            min_iterations=spec.worst_adversary_min_iterations,
            patience=spec.worst_adversary_patience,
            window=spec.worst_adversary_window,
            min_delta=spec.worst_adversary_min_delta,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def smoothed(curve: list[float] | np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average: point t is the mean of curve[max(0, t - window + 1) : t + 1]."""
    c = np.asarray(curve, dtype=np.float64)
    if c.size == 0:
        return c
    w = max(1, window)
    sums = np.cumsum(np.concatenate([[0.0], c]))
    t = np.arange(1, c.size + 1)
    lo = np.maximum(0, t - w)
    return (sums[t] - sums[lo]) / (t - lo)


def last_improvement(curve: list[float] | np.ndarray, rule: StopRule) -> int:
    """The iteration (0-based) of the smoothed curve's last new low, by rule.min_delta.

    Lows are counted from the first full window on (earlier points average fewer
    iterations and are noisier); before it, the first full window's index.
    """
    s = smoothed(curve, rule.window)
    first = min(max(rule.window, 1), s.size) - 1
    if first < 0:
        return 0
    margin = rule.min_delta * max(abs(float(s[first])), 1e-9)
    best, at = float(s[first]), first
    for t in range(first + 1, s.size):
        if s[t] < best - margin:
            best, at = float(s[t]), t
    return at


def should_stop(curve: list[float] | np.ndarray, rule: StopRule) -> str | None:
    """Why training stops after these iterations: "budget", "plateau", or None (go on)."""
    n = len(curve)
    if n >= rule.max_iterations:
        return "budget"
    if rule.patience <= 0 or n < max(rule.min_iterations, rule.window):
        return None
    if n - 1 - last_improvement(curve, rule) >= rule.patience:
        return "plateau"
    return None


class WorstAdversaryTrainer:
    """Trains `n_seeds` fresh adversaries against the evaluator's frozen agent."""

    def __init__(
        self,
        ev: Evaluator,
        n_seeds: int,
        batch_size: int,
        rule: StopRule | None = None,
        start: list[GaussianMLPPolicy] | None = None,
    ) -> None:
        """`start`: warm-start seed s from a copy of start[s] (a trained adversary that
        reads the agent's normalized observations); None: every seed fresh."""
        c = ev.config
        self.ev, self.config = ev, c
        # The attack is the same for every run it tests: the default TRPO with an MLP
        # critic, even against an agent trained with the rllab preset (docs/evaluation.md).
        attack = dataclasses.replace(c, trpo_preset="default")
        self.rule = rule or StopRule.from_spec(ev.spec)
        if start is not None:
            n_seeds = len(start)
        self.seeds = [ev.spec.seed + s for s in range(n_seeds)]
        self.herd: list[GaussianMLPPolicy] = []
        self.values: list[ValueMLP] = []
        self.opts: list[Any] = []
        for k, seed in enumerate(self.seeds):
            torch.manual_seed(seed)
            policy = build_policy(c, adversary=True)
            if start is not None:
                policy.load_state_dict(start[k].state_dict())
            value = ValueMLP(policy.obs_dim, c.hidden_sizes)
            self.herd.append(policy)
            self.values.append(value)
            self.opts.append(make_optimizer(c.optimizer, policy, value, attack, seed))
        self.e = c.envs_per_adversary
        self.n_steps = math.ceil(batch_size / self.e)
        self.curves: list[list[float]] = [[] for _ in self.seeds]
        self.stopped: list[str | None] = [None for _ in self.seeds]
        """Per seed: None while it trains, then "plateau" or "budget"."""

    @property
    def active(self) -> list[int]:
        return [s for s, why in enumerate(self.stopped) if why is None]

    def request(self, seeds: list[int]) -> CollectRequest:
        e = self.e
        ids = np.concatenate([s * e + np.arange(e) for s in seeds]) if seeds else np.zeros(0, int)
        return CollectRequest(
            adversary=np.repeat(np.asarray(seeds, dtype=np.int64), e),
            seed=self.ev.spec.seed,
            n_steps=self.n_steps,
            horizon=self.ev.horizon,
            deterministic=True,
            env_ids=ENV_ID_OFFSET + ids,
        )

    def weights(self) -> HerdWeights:
        return self.ev.pack(self.herd)

    def iteration(self) -> dict[int, float]:
        """One collection of the seeds still training, one update each; {seed index: R-hat
        before its update}. A seed whose curve stops falling (`should_stop`) leaves."""
        c, seeds = self.config, self.active
        if not seeds:
            return {}
        rollout = self.ev.engine.collect(self.request(seeds), self.weights())
        estimates = {}
        for k, s in enumerate(seeds):
            cols = np.arange(k * self.e, (k + 1) * self.e)
            estimates[s] = estimate_return(rollout, cols, self.ev.horizon)
            part = rollout.select(cols)
            assert part.adversary_actions is not None
            batch = policy_batch(
                part, part.adversary_actions, self.values[s], -1.0, c.gamma, c.gae_lambda
            )
            self.opts[s].update(batch)
            self.curves[s].append(estimates[s])
            self.stopped[s] = should_stop(self.curves[s], self.rule)
        return estimates

    def final_returns(self, deterministic: bool = True) -> np.ndarray:
        """(seeds, episodes): the agent's returns under each seed's final adversary."""
        adversary = np.arange(len(self.herd)).repeat(self.ev.spec.episodes)
        returns = self.ev.episodes(
            adversary, weights=self.weights(), adversary_deterministic=deterministic
        )
        return self.ev.per_group(returns)

    def action_std(self) -> list[float]:
        """Each seed's mean std of its Gaussian (exp(log_std), averaged over force axes)."""
        return [float(p.log_std.detach().exp().mean()) for p in self.herd]


def run_worst_adversary(
    ev: Evaluator,
    norm: Normalization,
    progress: Progress,
    units: float,
    rule: StopRule,
    save_to: str | None = None,
    start: list[GaussianMLPPolicy] | None = None,
) -> dict[str, Any]:
    """Train until each seed stops, then score; reports `units` of progress in all.
    `save_to`: write the strongest seed's adversary there (worker/rl/adversary_archive.py).
    `start`: warm-start the seeds from these trained adversaries (WorstAdversaryTrainer)."""
    s = ev.spec
    batch = s.worst_adversary_batch_size or ev.config.adversary_batch_size
    trainer = WorstAdversaryTrainer(ev, s.worst_adversary_seeds, batch, rule, start)
    n = rule.max_iterations
    step = units / (n + 1)
    done = 0.0
    for i in range(n):
        with torch_threads(1):  # small updates on shared cores: one thread is fastest
            estimates = trainer.iteration()
        if not estimates:
            break
        left = len(trainer.active)
        msg = f"worst adversary {i + 1}/{n}: R {np.mean(list(estimates.values())):.1f}"
        progress.report(f"{msg}, {left} of {len(trainer.seeds)} seeds training", step)
        done += step
    progress.report("worst adversary: scoring", units - step - done)
    scores = score_adversaries(
        ev, trainer.weights(), len(trainer.herd), mode=ev.spec.adversary_action
    )
    progress.report("worst adversary tested", step)
    per_seed = np.asarray(scores["returns"])
    out = summarize(per_seed, norm)
    out["seed_returns"] = out.pop("returns")
    worst = int(np.argmin(per_seed))
    if save_to is not None:
        _save_worst(ev, trainer, worst, float(per_seed[worst]), save_to)
    return {
        "archive": None if save_to is None else os.path.basename(save_to),
        **out,
        "std_over": "adversary seeds (each seed's lower mean over episodes)",
        "seeds": trainer.seeds,
        "worst_seed": worst,
        "worst_return": float(per_seed[worst]),
        "normalized_worst_return": norm.apply(float(per_seed[worst])),
        "scored_with": scores["scored_with"],
        "scoring": scores["scoring"],
        "deterministic_returns": scores["deterministic_returns"],
        "stochastic_returns": scores["stochastic_returns"],
        "episode_returns": scores["episode_returns"],
        "deterministic_episode_returns": scores["deterministic_episode_returns"],
        "stochastic_episode_returns": scores["stochastic_episode_returns"],
        "iterations": [len(c) for c in trainer.curves],
        "stopped": trainer.stopped,
        "stop_rule": rule.to_dict(),
        "max_iterations": rule.max_iterations,
        "batch_size": batch,
        "env_steps": [len(c) * trainer.n_steps * trainer.e for c in trainer.curves],
        "training_curves": trainer.curves,
        "smoothed_curves": [smoothed(c, rule.window).tolist() for c in trainer.curves],
        "curve": "R-hat (worker/rl/estimators.py) of each iteration's collection, before "
        "the seed's update",
        "action_std": trainer.action_std(),
        "force_bound": ev.force_bound,
        "bodies": list(ev.bodies),
        "optimizer": ev.config.optimizer,
    }


def _save_worst(
    ev: Evaluator, trainer: WorstAdversaryTrainer, worst: int, value: float, path: str
) -> None:
    from worker.rl.adversary_archive import AdversaryArchive, save_adversary

    source = {
        "trained_against": "the evaluated agent (results.json beside this file)",
        "seed": trainer.seeds[worst],
        "iterations": len(trainer.curves[worst]),
        "agent_return": value,
        "optimizer": ev.config.optimizer,
    }
    archive = AdversaryArchive(
        env_id=ev.config.env_id,
        bodies=tuple(ev.bodies),
        force_bound=float(ev.force_bound),
        policy=trainer.herd[worst],
        normalizer=ev.agent.normalizer,
        source=source,
    )
    save_adversary(path, archive)
