"""Training configuration: one dataclass, each field an option, the paper's values as defaults.

Each field is declared once with `option(...)` (worker/rl/options.py): type,
bounds, default and doc; `rolah train`'s flags and the REST API's TrainSpec
are derived from it. `TrainConfig.validate()` raises `ConfigError(field,
message)` naming the field; the CLI maps fields to flags and the REST API to
JSON fields, so both report the same problem in their own words. It needs
no MuJoCo (the env catalog is worker/rl/env_catalog.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from worker.rl.env_catalog import ENV_SPECS
from worker.rl.options import check, option, options, stored_values

METHODS = ("none", "rarl", "rap", "rolah", "rolah-all")
HERD_METHODS = ("rap", "rolah", "rolah-all")
"""The methods that train a herd of herd_size adversaries."""
OPTIMIZERS = ("trpo", "ppo")
TRPO_PRESETS = ("default", "rllab")
ADVERSARY_PRESETS = ("rarl-paper", "torso", "custom")

# Bounds of the options below, which the CLI and the API derive from them
# (docs/promises.md, promise 14: bounded requests).
MAX_ITERATIONS = 100_000
MAX_BATCH_SIZE = 1_000_000
MAX_HERD_SIZE = 64
MAX_HIDDEN = 2048
MAX_HORIZON = 100_000
MAX_SEED = 2**32 - 1
BODY_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]{0,63}$"


class ConfigError(ValueError):
    """A configuration value is invalid; `field` names it."""

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message


@dataclass
class TrainConfig:
    """A ROLAH training run (Algorithm 1) or one of its baselines.

    Every field is an option (worker/rl/options.py): its `doc` is the `--flag`'s help
    and the API field's description, its bounds are checked by `validate()`.
    """

    env_id: str = option(
        "Hopper-v5",
        choices=tuple(ENV_SPECS),
        flag="--env",
        doc="The task: one of gymnasium's v5 locomotion envs (worker/rl/env_catalog.py).",
    )
    method: str = option(
        "rolah",
        choices=METHODS,
        doc="none (no adversary), rarl (one adversary), rap (uniform population), "
        "rolah (worst-k for adversaries and agent), rolah-all (all adversaries updated, "
        "agent on worst-k).",
    )
    optimizer: str = option(
        "trpo",
        choices=OPTIMIZERS,
        doc="trpo (the paper's) or ppo, used for the agent and the adversaries.",
    )
    herd_size: int = option(
        10,
        low=0,
        high=MAX_HERD_SIZE,
        doc="m, adversaries in the herd (at least 1 for rap, rolah, rolah-all; "
        "forced to 1 for rarl, 0 for none).",
    )
    worst_k: int = option(
        3, low=1, high=MAX_HERD_SIZE, doc="k, the size of the worst-k set (at most herd_size)."
    )
    iterations: int = option(500, low=1, high=MAX_ITERATIONS, doc="T, training iterations.")
    batch_size: int = option(
        4000,
        low=1,
        high=MAX_BATCH_SIZE,
        doc="Agent env steps per iteration, pooled over the adversaries it trains against.",
    )
    adversary_batch_size: int = option(
        4000,
        low=1,
        high=MAX_BATCH_SIZE,
        doc="Env steps per adversary in the adversary phase: they estimate its return and, "
        "for the adversaries selected, are its update batch.",
    )
    estimation_batch_size: int = option(
        0,
        low=0,
        high=MAX_BATCH_SIZE,
        doc="Env steps per adversary in the agent phase's re-estimation; the worst-k's "
        "rollouts are the agent's batch. 0: batch_size // worst_k.",
    )
    envs_per_adversary: int = option(
        4,
        low=1,
        high=256,
        doc="Environments stepped in parallel for each adversary (and for no adversary).",
    )
    horizon: int = option(
        1000,
        low=1,
        high=MAX_HORIZON,
        doc="H, the episode length limit (truncation, bootstrapped).",
    )
    hidden_sizes: tuple[int, ...] = option(
        (256, 256, 256),
        low=1,
        high=MAX_HIDDEN,
        min_items=1,
        max_items=8,
        doc="MLP hidden layers of every policy and value network.",
    )
    gamma: float = option(0.995, low=0.0, high=1.0, doc="Discount factor.")
    gae_lambda: float = option(0.97, low=0.0, high=1.0, doc="GAE's lambda.")
    max_kl: float = option(0.01, low=1e-6, high=1.0, doc="TRPO's KL step size.")
    trpo_preset: str = option(
        "default",
        choices=TRPO_PRESETS,
        doc="default: this project's TRPO (CG damping 0.1, Fisher on a 20 % subsample, MLP "
        "critic, running observation normalization, episodes carried across collections); "
        "rllab: TRPO as rllab ran it for RARL (damping 1e-5, Fisher on the whole batch, "
        "LinearFeatureBaseline, raw observations, every collection from a reset), for "
        "agent and adversaries (docs/rl-core.md, deviations).",
    )
    ppo_clip: float = option(0.2, low=1e-3, high=1.0, doc="PPO's ratio clip epsilon.")
    ppo_epochs: int = option(10, low=1, high=1000, doc="PPO's epochs over each batch.")
    ppo_minibatch: int = option(64, low=1, high=MAX_BATCH_SIZE, doc="PPO's minibatch size.")
    ppo_lr: float = option(
        1e-4,
        low=1e-7,
        high=1.0,
        doc="PPO's Adam step size; 1e-4 at minibatch 64 suits 3 x 256 (docs/benchmarks.md).",
    )
    adversary: str = option(
        "rarl-paper",
        choices=ADVERSARY_PRESETS,
        doc="The bodies pushed: rarl-paper (RARL's experiments: Hopper's foot, Walker2d's "
        "feet, HalfCheetah's torso and feet), torso (the torso alone), custom "
        "(adversary_bodies). The bound is max_force * adv_fraction in every case.",
    )
    adversary_bodies: tuple[str, ...] = option(
        (),
        pattern=BODY_PATTERN,
        max_items=16,
        doc="adversary custom: the bodies the adversary pushes (none: the torso); "
        "`rolah train --adversary-bodies feet`: the env's feet.",
    )
    max_force: float = option(
        5.0, low=0.0, high=1e4, doc="RARL's max force per axis (N), before adv_fraction."
    )
    adv_fraction: float = option(
        1.0,
        low=0.0,
        high=100.0,
        doc="Scale on max_force (rllab-adv's adv_fraction, 1.0 in RARL's scripts): the "
        "adversary's bound per axis is max_force * adv_fraction.",
    )
    agent_batch: str = option(
        "fresh",
        choices=("fresh", "reuse"),
        doc="rolah, rolah-all: fresh (Algorithm 1) collects batch_size / |I| new steps "
        "against each worst-k member for the agent; reuse trains it on the re-estimation "
        "rollouts that chose the worst-k (fewer steps, biased toward unlucky windows).",
    )
    track_undisturbed: bool = option(
        True, doc="Also roll out the agent with no adversary each iteration (for metrics)."
    )
    seed: int = option(0, low=0, high=MAX_SEED, doc="Seed of the run (networks, envs, noise).")
    checkpoint_interval: int = option(
        10,
        low=1,
        high=MAX_ITERATIONS,
        doc="Iterations between checkpoints (the last iteration always writes one).",
    )
    num_procs: int = option(
        0,
        low=0,
        high=256,
        api=False,  # the service's worker chooses
        doc="Rollout processes; 0: one per core.",
    )
    extra: dict[str, Any] = option(
        factory=dict,
        api=False,
        cli=False,  # not a user option
        doc="Free-form notes stored with the run (not used by training).",
    )
    rap_batch: str = option(
        "shared",
        choices=("shared", "slots"),
        doc="rap only. shared (RAP's own): one batch of batch_size steps, each env drawing "
        "its member uniformly per episode; each member learns from its episodes' steps, "
        "the agent from the whole batch. slots (the old default): fixed env slots per "
        "member, an adversary phase of adversary_batch_size steps each, the agent's batch "
        "subsampled from the re-estimation rollouts (docs/rl-core.md).",
    )

    @property
    def bodies(self) -> tuple[str, ...]:
        """The bodies the adversary pushes: the preset's, or adversary_bodies for custom."""
        spec = ENV_SPECS[self.env_id]
        if self.adversary == "rarl-paper":
            return spec.rarl_bodies
        if self.adversary == "torso":
            return spec.default_bodies
        return spec.resolve_bodies(self.adversary_bodies)

    @property
    def force_bound(self) -> float:
        """The adversary's bound per axis, in N."""
        return self.max_force * self.adv_fraction

    def adversary_setting(self) -> dict[str, Any]:
        """What the adversary is: preset, bodies and bound (stored with metrics and results)."""
        return {
            "preset": self.adversary,
            "bodies": list(self.bodies),
            "force_bound": self.force_bound,
        }

    @property
    def rllab(self) -> bool:
        """TRPO as rllab ran it (`trpo_preset="rllab"`)."""
        return self.trpo_preset == "rllab"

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
        """Every option's type and bounds (options.check), then the cross-field checks:
        a herd for the herd methods, worst_k <= herd_size, trpo_preset rllab with trpo, the
        env's body names."""
        check(self, ConfigError)
        if self.method in HERD_METHODS:
            if self.herd_size < 1:
                raise ConfigError("herd_size", f"at least 1 for method {self.method}, got 0")
            if self.worst_k > self.herd_size:
                raise ConfigError(
                    "worst_k", f"must be at most herd_size ({self.herd_size}), got {self.worst_k}"
                )
        if self.trpo_preset == "rllab" and self.optimizer != "trpo":
            raise ConfigError(
                "trpo_preset", f"rllab is a TRPO preset; optimizer is {self.optimizer}"
            )
        spec = ENV_SPECS[self.env_id]
        if self.adversary != "custom" and self.adversary_bodies:
            raise ConfigError(
                "adversary_bodies",
                f"adversary {self.adversary} pushes {list(self.bodies)}; "
                "name bodies with adversary custom",
            )
        for body in self.adversary_bodies:
            if body not in spec.body_names:
                raise ConfigError(
                    "adversary_bodies",
                    f"unknown body {body!r} for {self.env_id}; one of {list(spec.body_names)}",
                )
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field, each tuple as a list."""
        d = dataclasses.asdict(self)
        for o in options(TrainConfig):
            if o.is_tuple:
                d[o.name] = list(d[o.name])
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(unknown[0], "unknown field")
        data = dict(data)
        if "adversary" not in data and "adversary_bodies" in data:
            data["adversary"] = "custom"  # a config stored before the presets
        return cls(**stored_values(cls, data))
