"""The tiny training configs the tests share: one declaration, overridden per test."""

from __future__ import annotations

from typing import Any

from worker.rl.config import TrainConfig

TINY_TRAIN: dict[str, Any] = {
    "env_id": "Hopper-v5",
    "method": "rolah",
    "herd_size": 2,
    "worst_k": 1,
    "iterations": 4,
    "batch_size": 200,
    "adversary_batch_size": 100,
    "envs_per_adversary": 2,
    "horizon": 100,
    "hidden_sizes": [16, 16],
    "checkpoint_interval": 1,
}
"""A run of seconds, as the API takes it (JSON: lists, no num_procs)."""


def tiny_config(method: str = "rolah", **overrides: Any) -> TrainConfig:
    """TINY_TRAIN as a TrainConfig in one rollout process, with `overrides` on top."""
    return TrainConfig.from_dict({**TINY_TRAIN, "method": method, "num_procs": 1, **overrides})


GAP_EVALUATE: dict[str, Any] = {
    "grid": "none",
    "episodes": 2,
    "noise": 0.0,
    "random_adversary": False,
    "worst_adversary_seeds": 2,
    "worst_adversary_iterations": 2,
    "worst_adversary_min_iterations": 1,
    "worst_adversary_batch_size": 200,
    "horizon": 50,
}
"""A study's evaluation cut to what the herd gap reads (own herd, worst adversary), tiny."""
