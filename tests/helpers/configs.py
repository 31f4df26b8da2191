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
