"""The herd trainer: learning, exact resume, checkpoint archive, metrics records."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from tests.helpers.learning import assert_learns, learning_config
from worker.rl.checkpoint import CheckpointError, load_agent, load_checkpoint, load_herd
from worker.rl.config import ConfigError, TrainConfig
from worker.rl.trainer import HerdTrainer


def tiny(method: str = "rolah", **kw: Any) -> TrainConfig:
    """This module's tiny run: a herd of 3, whole 1,000-step episodes, seed 5."""
    base = dict(herd_size=3, batch_size=300, adversary_batch_size=150, horizon=1000, seed=5)
    return tiny_config(method, **{**base, "checkpoint_interval": 10, **kw})


def flat_params(trainer: HerdTrainer) -> torch.Tensor:
    """Every parameter and buffer (a linear baseline's coefficients are a buffer), as float64."""
    modules = [trainer.agent, trainer.agent_value, *trainer.herd, *trainer.herd_values]
    return torch.cat(
        [t.detach().reshape(-1).double() for m in modules for t in m.state_dict().values()]
    )


@pytest.mark.parametrize(
    ("method", "procs"),
    [
        ("rolah", 1),
        ("rap", 1),
        ("rap-slots", 1),
        ("ppo-rarl", 1),
        ("rllab-rolah", 1),
        ("rllab-rap", 1),
        ("rllab-rarl", 1),
        pytest.param("rolah", 2, marks=pytest.mark.slow, id="rolah-2-processes"),
        pytest.param("rap", 2, marks=pytest.mark.slow, id="rap-2-processes"),
    ],
)
@pytest.mark.promise(10)
def test_stop_and_resume_equals_an_uninterrupted_run(
    tmp_path: Path, method: str, procs: int
) -> None:
    optimizer = "ppo" if method.startswith("ppo-") else "trpo"
    config = tiny(
        method.removeprefix("ppo-").removeprefix("rllab-").removesuffix("-slots"),
        rap_batch="slots" if method.endswith("-slots") else "shared",
        optimizer=optimizer,
        trpo_preset="rllab" if method.startswith("rllab-") else "default",
        ppo_epochs=2,
        num_procs=procs,
        envs_per_adversary=2 * procs,
    )
    with HerdTrainer(config) as straight:
        for _ in range(4):
            straight.run_iteration()
        expected = flat_params(straight)
    with HerdTrainer(config) as first:
        first.run_iteration()
        first.run_iteration()
        first.save_checkpoint(str(tmp_path / "ck.pt"))
    with HerdTrainer.from_checkpoint(str(tmp_path / "ck.pt")) as resumed:
        assert resumed.iteration == 2
        assert resumed.config.trpo_preset == config.trpo_preset  # recorded in the checkpoint
        resumed.run_iteration()
        metrics = resumed.run_iteration()
        got = flat_params(resumed)
    assert metrics.iteration == 4
    assert torch.equal(got, expected)


def test_short_hopper_run_improves_the_return() -> None:
    assert_learns(learning_config("none"))


def test_rolah_metrics_follow_the_worst_k(tmp_path: Path) -> None:
    with HerdTrainer(tiny("rolah", herd_size=4, worst_k=2)) as trainer:
        m = trainer.run_iteration()
    assert len(m.adversary_returns) == 4 and len(m.adversary_returns_before) == 4
    kth = sorted(m.adversary_returns)[1]
    assert m.worst_k == [i for i, r in enumerate(m.adversary_returns) if r <= kth]
    assert m.worst_k_mean == pytest.approx(np.mean([m.adversary_returns[i] for i in m.worst_k]))
    before_kth = sorted(m.adversary_returns_before)[1]
    assert m.updated_adversaries == [
        i for i, r in enumerate(m.adversary_returns_before) if r <= before_kth
    ]
    # adversary phase, re-estimation (4 members + the agent alone), then the agent's
    # fresh batch against the worst-k (Algorithm 1)
    assert m.agent_batch == "fresh"
    assert m.env_steps == 4 * 150 + 5 * 150 + m.agent_steps
    assert m.agent_steps >= trainer.config.batch_size
    assert -1.0 <= m.herd["rank_correlation"] <= 1.0
    assert 1 <= m.herd["near_min"] <= 4
    assert len(m.adversary_return_errors) == 4
    json.dumps(m.to_dict())  # a plain record


def test_rap_slots_keeps_the_old_two_phases() -> None:
    """rap_batch="slots" (the default before RAP's shared batch): every member on its own
    adversary-phase rollouts, the agent on batch_size samples of the re-estimation."""
    with HerdTrainer(tiny("rap", rap_batch="slots")) as trainer:
        m = trainer.run_iteration()
    assert m.updated_adversaries == [0, 1, 2] and m.agent_adversaries == [0, 1, 2]
    assert m.env_steps == 3 * 150 + 4 * 300  # m x adversary_batch_size, then m + 1 groups
    assert m.agent_steps == trainer.config.batch_size and m.extra == {}
    assert m.herd["rank_correlation"] is not None


def test_none_has_no_herd_and_rarl_one_adversary() -> None:
    with HerdTrainer(tiny("none")) as none, HerdTrainer(tiny("rarl")) as rarl:
        mn, mr = none.run_iteration(), rarl.run_iteration()
    assert none.m == 0 and mn.adversary_returns == [] and mn.updated_adversaries == []
    assert rarl.m == 1 and mr.updated_adversaries == [0] and mr.agent_adversaries == [0]


@pytest.mark.promise(10, 11)
def test_checkpoint_is_a_weights_only_archive(tmp_path: Path) -> None:
    path = tmp_path / "ck.pt"
    with HerdTrainer(tiny()) as trainer:
        trainer.run_iteration()
        trainer.save_checkpoint(str(path))
        agent_state = {k: v.clone() for k, v in trainer.agent.state_dict().items()}
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "rolah-checkpoint" and raw["version"] == 1
    assert set(raw) >= {"agent", "herd", "herd_optimizers", "normalizer", "rng", "engine"}
    assert len(raw["herd"]) == 3 and raw["iteration"] == 1
    agent = load_agent(path)
    for k, v in agent.policy.state_dict().items():
        assert torch.equal(v, agent_state[k])
    assert len(load_herd(path)) == 3
    action = agent.act(np.zeros(11))
    assert action.shape == (3,) and np.all(np.abs(action) <= 1)
    assert not list(tmp_path.glob(".tmp-*")), "temp file left behind"


@pytest.mark.promise(9, 11)
def test_foreign_and_torn_files_are_refused(tmp_path: Path) -> None:
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    (tmp_path / "torn.pt").write_bytes(b"PK\x03\x04 not a zip")
    for name in ("other.pt", "torn.pt"):
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / name)


def test_invalid_config_names_the_field() -> None:
    with pytest.raises(ConfigError) as err:
        HerdTrainer(tiny(herd_size=3, worst_k=4))
    assert err.value.field == "worst_k"
