"""Training configuration: one dataclass, each field documented, the paper's values as defaults.

`TrainConfig.validate()` raises `ConfigError(field, message)` naming the field;
the CLI maps fields to flags and the REST API to JSON fields, so both report
the same problem in their own words.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

METHODS = ("none", "rarl", "rap", "rolah", "rolah-all")
OPTIMIZERS = ("trpo", "ppo")

# Upper bounds shared by the CLI and the API (PROMISES.md 14).
MAX_ITERATIONS = 100_000
MAX_BATCH_SIZE = 1_000_000
MAX_HERD_SIZE = 64
MAX_HIDDEN = 2048
MAX_SEED = 2**32 - 1


class ConfigError(ValueError):
    """A configuration value is invalid; `field` names it."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message


@dataclass
class TrainConfig:
    """A ROLAH training run (Algorithm 1) or one of its baselines."""

    env_id: str = "Hopper-v5"
    """MuJoCo task: Hopper-v5, Walker2d-v5 or HalfCheetah-v5."""
    method: str = "rolah"
    """none (no adversary), rarl (one adversary), rap (uniform population),
    rolah (worst-k for adversaries and agent), rolah-all (all adversaries
    updated, agent on worst-k)."""
    optimizer: str = "trpo"
    """trpo (the paper's) or ppo, used for the agent and the adversaries."""
    herd_size: int = 10
    """m, adversaries in the herd (forced to 1 for rarl, 0 for none)."""
    worst_k: int = 3
    """k, the size of the worst-k set."""
    iterations: int = 500
    """T, training iterations."""
    batch_size: int = 4000
    """Agent env steps per iteration, pooled over the adversaries it trains against."""
    adversary_batch_size: int = 4000
    """Env steps per adversary in the adversary phase: they estimate its return
    and, for the adversaries selected, are its update batch."""
    estimation_batch_size: int = 0
    """Env steps per adversary in the agent phase's re-estimation; the worst-k's
    rollouts are the agent's batch. 0: batch_size // worst_k."""
    envs_per_adversary: int = 4
    """Environments stepped in parallel for each adversary (and for no adversary)."""
    horizon: int = 1000
    """H, the episode length limit (truncation, bootstrapped)."""
    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """MLP hidden layers of every policy and value network."""
    gamma: float = 0.995
    gae_lambda: float = 0.97
    max_kl: float = 0.01
    """TRPO's KL step size."""
    ppo_clip: float = 0.2
    ppo_epochs: int = 10
    ppo_minibatch: int = 64
    ppo_lr: float = 1e-4
    """PPO's Adam step size; 1e-4 at minibatch 64 suits 3 x 256 (docs/benchmarks.md)."""
    adversary_bodies: tuple[str, ...] = ()
    """Bodies the adversary pushes; () takes the env's default (the torso)."""
    max_force: float = 5.0
    """RARL's max force per axis, before adv_fraction."""
    adv_fraction: float = 0.25
    """Scale on max_force: the adversary's bound is max_force * adv_fraction."""
    track_undisturbed: bool = True
    """Also roll out the agent with no adversary each iteration (for metrics)."""
    seed: int = 0
    checkpoint_interval: int = 10
    """Iterations between checkpoints (the last iteration always writes one)."""
    num_procs: int = 0
    """Rollout processes; 0: one per core."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes stored with the run (not used by training)."""

    @property
    def n_adversaries(self) -> int:
        if self.method == "none":
            return 0
        if self.method == "rarl":
            return 1
        return self.herd_size

    @property
    def k(self) -> int:
        return min(self.worst_k, max(self.n_adversaries, 1))

    @property
    def estimation_steps(self) -> int:
        return self.estimation_batch_size or max(1, self.batch_size // self.k)

    def validate(self) -> TrainConfig:
        from worker.rl.envs import ENV_SPECS  # local: envs imports mujoco

        if self.env_id not in ENV_SPECS:
            raise ConfigError("env_id", f"unknown env {self.env_id!r}; one of {sorted(ENV_SPECS)}")
        if self.method not in METHODS:
            raise ConfigError("method", f"unknown method {self.method!r}; one of {list(METHODS)}")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError("optimizer", f"one of {list(OPTIMIZERS)}, got {self.optimizer!r}")
        _int_in("iterations", self.iterations, 1, MAX_ITERATIONS)
        _int_in("batch_size", self.batch_size, 1, MAX_BATCH_SIZE)
        _int_in("adversary_batch_size", self.adversary_batch_size, 1, MAX_BATCH_SIZE)
        _int_in("estimation_batch_size", self.estimation_batch_size, 0, MAX_BATCH_SIZE)
        _int_in("envs_per_adversary", self.envs_per_adversary, 1, 256)
        _int_in("horizon", self.horizon, 1, 100_000)
        _int_in("seed", self.seed, 0, MAX_SEED)
        _int_in("checkpoint_interval", self.checkpoint_interval, 1, MAX_ITERATIONS)
        _int_in("num_procs", self.num_procs, 0, 256)
        _int_in("ppo_epochs", self.ppo_epochs, 1, 1000)
        _int_in("ppo_minibatch", self.ppo_minibatch, 1, MAX_BATCH_SIZE)
        if self.method in ("rap", "rolah", "rolah-all"):
            _int_in("herd_size", self.herd_size, 1, MAX_HERD_SIZE)
            _int_in("worst_k", self.worst_k, 1, MAX_HERD_SIZE)
            if self.worst_k > self.herd_size:
                raise ConfigError(
                    "worst_k", f"must be at most herd_size ({self.herd_size}), got {self.worst_k}"
                )
        if not self.hidden_sizes or len(self.hidden_sizes) > 8:
            raise ConfigError("hidden_sizes", "between 1 and 8 hidden layers")
        for h in self.hidden_sizes:
            _int_in("hidden_sizes", h, 1, MAX_HIDDEN)
        for name in ("gamma", "gae_lambda"):
            _float_in(name, getattr(self, name), 0.0, 1.0)
        _float_in("max_kl", self.max_kl, 1e-6, 1.0)
        _float_in("ppo_clip", self.ppo_clip, 1e-3, 1.0)
        _float_in("ppo_lr", self.ppo_lr, 1e-7, 1.0)
        _float_in("max_force", self.max_force, 0.0, 1e4)
        _float_in("adv_fraction", self.adv_fraction, 0.0, 100.0)
        spec = ENV_SPECS[self.env_id]
        for body in self.adversary_bodies:
            if body not in spec.body_names:
                raise ConfigError(
                    "adversary_bodies",
                    f"unknown body {body!r} for {self.env_id}; one of {list(spec.body_names)}",
                )
        return self

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["adversary_bodies"] = list(self.adversary_bodies)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(unknown[0], "unknown field")
        d = dict(data)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(d["hidden_sizes"])
        if "adversary_bodies" in d:
            d["adversary_bodies"] = tuple(d["adversary_bodies"])
        return cls(**d)


def _int_in(name: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(name, f"must be an integer, got {value!r}")
    if not low <= value <= high:
        raise ConfigError(name, f"must be between {low} and {high}, got {value}")


def _float_in(name: str, value: object, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(name, f"must be a number, got {value!r}")
    if not low <= float(value) <= high:  # NaN fails both comparisons
        raise ConfigError(name, f"must be between {low} and {high}, got {value}")
