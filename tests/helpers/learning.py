"""The learning tests' shared shape: a short fixed-seed Hopper run must improve its return."""

from __future__ import annotations

from typing import Any

import numpy as np

from tests.helpers.configs import tiny_config
from worker.rl.config import TrainConfig
from worker.rl.trainer import HerdTrainer


def learning_config(method: str = "none", **overrides: Any) -> TrainConfig:
    """10 iterations of 2,000 agent steps, 64 x 64 nets, whole 1,000-step episodes, seed 0."""
    base = dict(
        iterations=10,
        batch_size=2000,
        adversary_batch_size=4000,
        envs_per_adversary=4,
        horizon=1000,
        hidden_sizes=(64, 64),
        checkpoint_interval=10,
        seed=0,
    )
    return tiny_config(method, **{**base, **overrides})


def assert_learns(config: TrainConfig, factor: float = 3.0) -> list[float]:
    """Run it; the last two iterations' undisturbed R-hat must beat `factor` x the first's."""
    with HerdTrainer(config) as trainer:
        returns = [trainer.run_iteration().undisturbed_return for _ in range(config.iterations)]
    assert all(r is not None for r in returns), returns
    first, last = float(returns[0]), float(np.mean(returns[-2:]))  # type: ignore[arg-type]
    assert last > factor * first, returns
    return [float(r) for r in returns]  # type: ignore[arg-type]
