"""What the rollout engine exchanges: herd weights in, collection requests in, rollouts out.

The data types of a collection, apart from the engine that runs it
(`rollout.RolloutEngine`) and the loop that steps it (`stepping.EnvSlice`):
`HerdWeights` (the agent's and the herd's weights as arrays, sent to every
process), `CollectRequest` (which envs, which adversary each, how long),
`Rollout` (the trajectories, time-major). The R-hat the herd is ranked by
is worker/rl/estimators.py's. Only numpy is needed here; torch and MuJoCo
are the engine's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from worker.rl.envs import Physics
    from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer

NO_ADVERSARY = -1
RANDOM_ADVERSARY = -2
"""A uniformly random adversary: actions drawn from U[-1, 1] each step."""
DRAW_MEMBER = -3
"""RAP's population: at every episode start the env draws its herd member uniformly
from its own generator, and keeps it for the whole episode (`Rollout.members`)."""


@runtime_checkable
class RawPolicy(Protocol):
    """An agent that acts on raw observations itself (an outside policy,
    worker/rl/outside_policy.py): the engine calls it instead of the agent's MLP."""

    act_dim: int

    def act_raw(self, obs: np.ndarray) -> np.ndarray:
        """Mean actions (E, act_dim), unclipped, for raw float32 observations (E, obs_dim)."""
        ...


@dataclass
class HerdWeights:
    """Weights of the agent and the herd as float32 arrays, ready to send to processes."""

    obs_mean: np.ndarray
    obs_inv_std: np.ndarray
    obs_clip: float
    agent: list[tuple[np.ndarray, np.ndarray]]
    agent_log_std: np.ndarray
    herd: list[tuple[np.ndarray, np.ndarray]]
    """Per layer: W of shape (m, in, out) and b of shape (m, 1, out)."""
    herd_log_std: np.ndarray
    """(m, adversary_dim)."""
    agent_fn: RawPolicy | None = None
    """An outside agent (then `agent` is empty); the normalizer is then the adversaries' only."""

    @classmethod
    def pack(
        cls,
        normalizer: RunningNormalizer,
        agent: GaussianMLPPolicy | RawPolicy,
        herd: list[GaussianMLPPolicy],
    ) -> HerdWeights:
        mean, inv_std = normalizer.scale()
        if isinstance(agent, RawPolicy):
            agent_layers, agent_log_std = [], np.zeros(agent.act_dim, np.float32)
        else:
            agent_layers = agent.mlp_weights()
            agent_log_std = agent.log_std.detach().numpy().astype(np.float32)
        layers = [policy.mlp_weights() for policy in herd]
        stacked = [
            (np.stack([p[i][0] for p in layers]), np.stack([p[i][1] for p in layers])[:, None])
            for i in range(len(layers[0]) if layers else 0)
        ]
        log_std = (
            np.stack([p.log_std.detach().numpy() for p in herd]).astype(np.float32)
            if herd
            else np.zeros((0, 0), np.float32)
        )
        return cls(
            obs_mean=mean,
            obs_inv_std=inv_std,
            obs_clip=normalizer.clip,
            agent=agent_layers,
            agent_log_std=agent_log_std,
            herd=stacked,
            herd_log_std=log_std,
            agent_fn=agent if isinstance(agent, RawPolicy) else None,
        )


@dataclass
class CollectRequest:
    """What to collect: E envs, each with its adversary, for n_steps steps or n episodes."""

    adversary: np.ndarray
    """(E,) int: herd index per env, NO_ADVERSARY, RANDOM_ADVERSARY or DRAW_MEMBER."""
    seed: int
    """Seeds each new env's generator, with its env id."""
    n_steps: int = 0
    """> 0: training mode, every env steps exactly n_steps; its episode goes on
    in the next collection that names the same env id (unless `fresh_start`)."""
    n_episodes: int = 0
    """> 0: evaluation mode, fresh envs each run n_episodes whole episodes."""
    horizon: int = 1000
    deterministic: bool = False
    """The agent acts with its mean action."""
    adversary_deterministic: bool = False
    action_noise: float = 0.0
    """Std of Gaussian noise added to the agent's (clipped) action."""
    fresh_start: bool = False
    """Training mode: every env starts the collection from a reset (its slot keeps its
    generators, so the run stays deterministic and resumable), as rllab's batch sampler
    starts every path at a reset; the episode cut at the end is not carried on."""
    physics: list[Physics] | None = None
    """(E,) per-env model parameters; None: nominal."""
    record: bool = True
    """Keep the trajectories; False keeps only episode returns."""
    env_ids: np.ndarray | None = None
    """(E,) global id of each env; None: 0..E-1. Evaluation requests (n_episodes > 0)
    may repeat ids: an id only seeds the env's generator (the evaluation suite gives
    episode j of every grid cell the id j)."""

    @property
    def persistent(self) -> bool:
        return self.n_steps > 0

    def ids(self) -> np.ndarray:
        return np.arange(len(self.adversary)) if self.env_ids is None else self.env_ids

    def sliced(self, envs: np.ndarray) -> CollectRequest:
        physics = None if self.physics is None else [self.physics[i] for i in envs]
        return replace(
            self, adversary=self.adversary[envs], physics=physics, env_ids=self.ids()[envs]
        )


_TRAJECTORY_FIELDS = (
    "obs",
    "agent_actions",
    "adversary_actions",
    "rewards",
    "terminated",
    "truncated",
    "final_obs",
    "members",
)


@dataclass
class Rollout:
    """A collection's trajectories, time-major: arrays are (T, E, ...).

    `truncated` marks steps where the episode reached the horizon H; the last
    step of a training collection is cut (the episode goes on next time).
    `final_obs` holds the next observation wherever a value must be
    bootstrapped: truncated steps, and the last step unless it terminated.
    """

    adversary: np.ndarray
    episode_returns: list[list[float]]
    """Per env, the returns of the episodes that ended during the collection."""
    episode_lengths: list[list[int]]
    partial_returns: np.ndarray
    """(E,) return so far of the episode in progress at the end."""
    partial_lengths: np.ndarray
    obs: np.ndarray | None = None
    agent_actions: np.ndarray | None = None
    adversary_actions: np.ndarray | None = None
    rewards: np.ndarray | None = None
    terminated: np.ndarray | None = None
    truncated: np.ndarray | None = None
    final_obs: np.ndarray | None = None
    members: np.ndarray | None = None
    """(T, E) int: the herd member behind each step; for an env without draws
    (not DRAW_MEMBER), its adversary code every step. A DRAW_MEMBER env's member
    changes only where an episode ends."""
    norm: tuple[np.ndarray, np.ndarray, float] | None = None
    """(mean, inv_std, clip) the policies normalized observations with."""

    @property
    def n_steps(self) -> int:
        return 0 if self.rewards is None else int(self.rewards.size)

    def completed_returns(self, envs: np.ndarray | None = None) -> list[float]:
        envs = np.arange(len(self.adversary)) if envs is None else envs
        return [r for e in envs for r in self.episode_returns[int(e)]]

    def select(self, envs: np.ndarray) -> Rollout:
        """The trajectories of a subset of envs (columns)."""
        arrays = {
            f: (None if getattr(self, f) is None else getattr(self, f)[:, envs])
            for f in _TRAJECTORY_FIELDS
        }
        return replace(
            self,
            adversary=self.adversary[envs],
            episode_returns=[self.episode_returns[e] for e in envs],
            episode_lengths=[self.episode_lengths[e] for e in envs],
            partial_returns=self.partial_returns[envs],
            partial_lengths=self.partial_lengths[envs],
            **arrays,
        )

    def normalized(self, obs: np.ndarray) -> np.ndarray:
        assert self.norm is not None
        mean, inv_std, clip = self.norm
        return np.clip((obs - mean) * inv_std, -clip, clip).astype(np.float32)


def concat_rollouts(parts: list[Rollout]) -> Rollout:
    """Join rollouts along the env axis (shorter ones padded with zeros at the end)."""
    arrays: dict[str, np.ndarray | None] = {}
    for f in _TRAJECTORY_FIELDS:
        items = [getattr(p, f) for p in parts]
        if items[0] is None:
            arrays[f] = None
            continue
        T = max(a.shape[0] for a in items)
        fill = NO_ADVERSARY if f == "members" else 0
        padded = [
            np.pad(a, [(0, T - a.shape[0])] + [(0, 0)] * (a.ndim - 1), constant_values=fill)
            for a in items
        ]
        arrays[f] = np.concatenate(padded, axis=1)
    return Rollout(
        adversary=np.concatenate([p.adversary for p in parts]),
        episode_returns=[r for p in parts for r in p.episode_returns],
        episode_lengths=[n for p in parts for n in p.episode_lengths],
        partial_returns=np.concatenate([p.partial_returns for p in parts]),
        partial_lengths=np.concatenate([p.partial_lengths for p in parts]),
        norm=parts[0].norm,
        **arrays,  # type: ignore[arg-type]
    )
