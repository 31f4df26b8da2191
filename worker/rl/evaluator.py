"""What every stage of the evaluation suite shares: the evaluator, normalization, progress.

`Evaluator` holds one agent, one spec and one rollout engine and runs whole
episodes as one batched collection (`episodes`); `Normalization` and
`summarize` turn returns into the recorded numbers; `Progress` turns units of
work into progress callbacks. The suite (`evaluation`) and the worst-adversary
stage (`worst_adversary`) both build on these. docs/evaluation.md defines
each number.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from worker.rl.checkpoint import Agent
from worker.rl.envs import Physics
from worker.rl.eval_spec import REFERENCE_SOURCE, EvalSpec, reference_score
from worker.rl.rollout import RolloutEngine
from worker.rl.trajectories import CollectRequest, HerdWeights

if TYPE_CHECKING:
    from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
    from worker.rl.outside_policy import OutsideAgent

ProgressFn = Callable[[float, str], None]


@dataclass(frozen=True)
class Normalization:
    """normalized return = return / reference."""

    kind: str
    """"reference": a per-env expert score; "nominal": the agent's undisturbed mean return."""
    reference: float
    source: str

    def apply(self, value: float) -> float | None:
        """None where the reference is not positive (the ratio would mislead)."""
        return float(value / self.reference) if self.reference > 0 else None

    def to_dict(self) -> dict[str, Any]:
        return {"normalization": self.kind, "reference": self.reference, "source": self.source}


def summarize(returns: Sequence[float] | np.ndarray, norm: Normalization) -> dict[str, Any]:
    """Mean and std (population, ddof=0) of returns, raw and normalized, with the definition."""
    r = np.asarray(returns, dtype=np.float64)
    mean, std = float(r.mean()), float(r.std())
    n_std = norm.apply(std)
    return {
        "returns": r.tolist(),
        "mean": mean,
        "std": std,
        "normalized_mean": norm.apply(mean),
        "normalized_std": None if n_std is None else abs(n_std),
        **norm.to_dict(),
    }


class Progress:
    """Turns units of work done into progress(fraction, message) calls."""

    def __init__(self, total: float, fn: ProgressFn | None) -> None:
        self.total, self.done, self.fn = max(total, 1e-9), 0.0, fn

    def report(self, message: str, units: float = 0.0) -> None:
        self.done = min(self.total, self.done + units)
        if self.fn is not None:
            self.fn(self.done / self.total, message)


class Evaluator:
    """One agent, one spec, one engine: runs the batched evaluations."""

    def __init__(self, agent: Agent | OutsideAgent, spec: EvalSpec) -> None:
        c = agent.config
        self.agent, self.spec, self.config = agent, spec, c
        self.outside = not isinstance(agent, Agent)
        """An outside policy (worker/rl/outside_policy.py): it reads raw observations."""
        self.horizon = spec.horizon or c.horizon
        self.bodies = c.bodies
        self.force_bound = spec.force_bound or c.max_force * c.adv_fraction
        self.engine = RolloutEngine(c.env_id, self.bodies, self.force_bound, spec.num_procs)
        self.weights = self.pack([])

    def pack(
        self, herd: list[GaussianMLPPolicy], normalizer: RunningNormalizer | None = None
    ) -> HerdWeights:
        """The agent and a herd; the herd reads observations through `normalizer` (default the
        agent's; an outside agent's is only the adversaries')."""
        return HerdWeights.pack(normalizer or self.agent.normalizer, self.agent.policy, herd)

    def episodes(
        self,
        adversary: np.ndarray,
        *,
        physics: list[Physics] | None = None,
        action_noise: float = 0.0,
        weights: HerdWeights | None = None,
        engine: RolloutEngine | None = None,
        adversary_deterministic: bool = True,
        agent_deterministic: bool = True,
    ) -> np.ndarray:
        """One whole episode per env, in one collection; env i starts as episode i % episodes.

        The agent acts with its mean action (the tests' rule; `agent_deterministic=False`
        samples, as in training). Trained adversaries act with their mean action, or sample
        from their Gaussian (`adversary_deterministic=False`). Sampling noise is drawn from
        the env's generator, so it is reproducible."""
        n = len(adversary)
        req = CollectRequest(
            adversary=np.asarray(adversary, dtype=np.int64),
            seed=self.spec.seed,
            n_episodes=1,
            horizon=self.horizon,
            deterministic=agent_deterministic,
            adversary_deterministic=adversary_deterministic,
            action_noise=action_noise,
            physics=physics,
            record=False,
            env_ids=np.arange(n) % self.spec.episodes,
        )
        rollout = (engine or self.engine).collect(req, weights or self.weights)
        return np.array([r[0] for r in rollout.episode_returns])

    def per_group(self, returns: np.ndarray) -> np.ndarray:
        """(groups, episodes) from returns laid out group after group."""
        return returns.reshape(-1, self.spec.episodes)

    def close(self) -> None:
        self.engine.close()


_KINDS = ("deterministic", "stochastic")
ADVERSARY_ACTIONS = ("lower", "mean", "sample")
"""How a trained adversary is scored: the lower of both, its mean action, or sampling."""


def score_adversaries(
    ev: Evaluator,
    weights: HerdWeights,
    n_members: int,
    engine: RolloutEngine | None = None,
    mode: str = "lower",
) -> dict[str, Any]:
    """The agent's return under each of a herd's `n_members` trained adversaries.

    Each member runs `episodes` episodes with its mean action and (mode "lower")
    again sampling from its Gaussian, on the same initial states; a member's
    return is the lower of its two means (`scored_with` names which), so an
    adversary whose std is still wide is not scored weaker than it trained.
    """
    adversary = np.arange(n_members).repeat(ev.spec.episodes)
    runs: dict[str, np.ndarray] = {}
    for name, deterministic in (("deterministic", True), ("stochastic", False)):
        if mode == ("sample" if deterministic else "mean"):
            continue
        returns = ev.episodes(
            adversary, weights=weights, engine=engine, adversary_deterministic=deterministic
        )
        runs[name] = ev.per_group(returns)
    means = {name: r.mean(axis=1) for name, r in runs.items()}
    names = list(runs)
    pick = np.argmin(np.stack([means[k] for k in names]), axis=0)  # ties: deterministic
    chosen = [names[int(i)] for i in pick]
    episode_returns = [runs[k][m].tolist() for m, k in enumerate(chosen)]
    return {
        "returns": [float(means[k][m]) for m, k in enumerate(chosen)],
        "scored_with": chosen,
        "scoring": {
            "lower": "the lower of the mean-action and the sampled-action mean return",
            "mean": "the mean action",
            "sample": "actions sampled from the adversary's Gaussian",
        }[mode],
        "episode_returns": episode_returns,
        **{f"{k}_returns": means[k].tolist() if k in means else None for k in _KINDS},
        **{f"{k}_episode_returns": runs[k].tolist() if k in runs else None for k in _KINDS},
    }


def make_normalization(kind: str, env_id: str, undisturbed_mean: float) -> Normalization:
    if kind == "reference":
        return Normalization("reference", reference_score(env_id), f"{REFERENCE_SOURCE}, {env_id}")
    return Normalization("nominal", undisturbed_mean, "the agent's undisturbed mean return")
