"""The registered gymnasium envs: the checker, equality with gymnasium's own env, adversaries."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from tests.helpers.configs import tiny_config
from worker.rl.batches import torch_threads
from worker.rl.gym_envs import GYM_IDS
from worker.rl.trainer import HerdTrainer

IDS = sorted(GYM_IDS)


def rollout(env: gym.Env, seed: int, steps: int = 200) -> list[tuple]:
    """(obs, reward, terminated, truncated, force) per step; actions from a fixed RNG."""
    rng = np.random.default_rng(11)
    obs, _ = env.reset(seed=seed)
    out: list[tuple] = [(obs, 0.0, False, False, None)]
    for _ in range(steps):
        action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, reward, terminated, truncated, info.get("adversary_force")))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append((obs, 0.0, False, False, None))
    return out


@pytest.mark.parametrize("adversary", ["none", "random"])
@pytest.mark.parametrize("gym_id", IDS)
def test_gymnasium_env_checker_passes(gym_id: str, adversary: str) -> None:
    env = gym.make(gym_id, adversary=adversary)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # gymnasium's own envs too
        check_env(env.unwrapped)
    assert env.spec is not None and env.spec.max_episode_steps == 1000


@pytest.mark.parametrize("gym_id", IDS)
def test_silent_adversary_equals_gymnasium_bit_for_bit(gym_id: str) -> None:
    ours = gym.make(gym_id, adversary="none")
    theirs = gym.make(GYM_IDS[gym_id])
    assert ours.observation_space == theirs.observation_space
    assert ours.action_space == theirs.action_space
    a, b = rollout(ours, seed=5), rollout(theirs, seed=5)
    assert len(a) == len(b)
    for (o1, r1, t1, u1, f1), (o2, r2, t2, u2, _) in zip(a, b, strict=True):
        assert np.array_equal(o1, o2)
        assert o1.dtype == o2.dtype == np.float64
        assert (r1, t1, u1) == (r2, t2, u2)
        assert f1 is None or not f1.any()


def test_time_limit_truncates_at_1000_steps() -> None:
    env = gym.make("rolah/HalfCheetahAdv-v5", adversary="random")
    env.reset(seed=0)
    for i in range(1000):
        _, _, terminated, truncated, _ = env.step(np.zeros(6, dtype=np.float32))
        assert not terminated
        assert truncated == (i == 999)


@pytest.mark.parametrize("gym_id", IDS)
def test_random_adversary_pushes_within_the_bound(gym_id: str) -> None:
    bound = 3.0
    pushed = rollout(gym.make(gym_id, adversary="random", force_bound=bound), seed=5)
    again = rollout(gym.make(gym_id, adversary="random", force_bound=bound), seed=5)
    silent = rollout(gym.make(gym_id, adversary="none"), seed=5)
    assert not np.array_equal(pushed[5][0], silent[5][0])
    forces = np.array([f for *_, f in pushed if f is not None])
    unwrapped = gym.make(gym_id).unwrapped
    assert forces.shape[1] == 2 * len(unwrapped.bodies)  # type: ignore[attr-defined]
    assert np.abs(forces).max() <= bound
    assert np.abs(forces).max() > 0.5 * bound
    for x, y in zip(pushed, again, strict=True):  # the env's seeded RNG
        assert np.array_equal(x[0], y[0])


def test_default_bodies_are_the_rarl_paper_presets() -> None:
    bodies = {i: gym.make(i).unwrapped.bodies for i in IDS}  # type: ignore[attr-defined]
    assert bodies == {
        "rolah/HalfCheetahAdv-v5": ("torso", "bfoot", "ffoot"),
        "rolah/HopperAdv-v5": ("foot",),
        "rolah/Walker2dAdv-v5": ("foot", "foot_left"),
    }
    env = gym.make("rolah/Walker2dAdv-v5", adversary_bodies="torso", mass_coef=1.5)
    assert env.unwrapped.bodies == ("torso",)  # type: ignore[attr-defined]
    assert env.unwrapped.force_bound == 5.0  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A tiny rolah run of one iteration (Hopper, herd of 2, the foot), saved."""
    path = tmp_path_factory.mktemp("ck") / "iter-000001.pt"
    config = tiny_config(iterations=1)
    with torch_threads(1), HerdTrainer(config) as trainer:
        trainer.run_iteration()
        trainer.save_checkpoint(str(path))
    yield str(path)


def test_frozen_adversary_acts_deterministically_within_the_bound(checkpoint: str) -> None:
    def run(index: int) -> list[tuple]:
        env = gym.make("rolah/HopperAdv-v5", adversary_checkpoint=checkpoint, adversary_index=index)
        assert env.unwrapped.bodies == ("foot",)  # type: ignore[attr-defined]
        return rollout(env, seed=3, steps=100)

    first, again, other = run(0), run(0), run(1)
    for x, y in zip(first, again, strict=True):
        assert np.array_equal(x[0], y[0])
        assert x[1] == y[1]
    forces = np.array([f for *_, f in first if f is not None])
    assert np.abs(forces).max() <= 5.0
    assert np.abs(forces).max() > 0
    silent = rollout(gym.make("rolah/HopperAdv-v5", adversary="none"), seed=3, steps=100)
    assert not np.array_equal(first[20][0], silent[20][0])
    assert not np.array_equal(first[20][4], other[20][4])
    env = gym.make("rolah/HopperAdv-v5", adversary_checkpoint=checkpoint).unwrapped
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env)


def test_frozen_adversary_refuses_a_mismatch(checkpoint: str) -> None:
    with pytest.raises(ValueError, match="adversary_index"):
        gym.make("rolah/HopperAdv-v5", adversary_checkpoint=checkpoint, adversary_index=2)
    with pytest.raises(ValueError, match="adversary_checkpoint"):
        gym.make("rolah/Walker2dAdv-v5", adversary_checkpoint=checkpoint)
    with pytest.raises(ValueError, match="adversary_bodies"):
        gym.make("rolah/HopperAdv-v5", adversary_checkpoint=checkpoint, adversary_bodies="torso")
    with pytest.raises(ValueError, match="adversary_checkpoint"):
        gym.make("rolah/HopperAdv-v5", adversary="checkpoint")


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"adversary": "gremlin"}, "adversary"),
        ({"adversary_bodies": ("wing",)}, "adversary_bodies"),
        ({"force_bound": -1.0}, "force_bound"),
        ({"mass_coef": 0.0}, "mass_coef"),
        ({"friction_coef": -2.0}, "friction_coef"),
        ({"mass_body": "wing"}, "mass_body"),
        ({"render_mode": "human"}, "render_mode"),
        ({"adversary_checkpoint": "/nonexistent.pt"}, "nonexistent"),
    ],
)
def test_bad_kwargs_raise_value_error_naming_the_kwarg(kwargs: dict, named: str) -> None:
    with warnings.catch_warnings(), pytest.raises(ValueError, match=named):
        warnings.filterwarnings("ignore", message=".*render_mode.*")  # gymnasium's make warns
        gym.make("rolah/HopperAdv-v5", **kwargs)


def test_module_prefixed_id_makes_the_env() -> None:
    env = gym.make("worker.rl.gym_envs:rolah/HopperAdv-v5")
    obs, info = env.reset(seed=0)
    assert obs.shape == (11,) and "x_position" in info


def test_physics_coefficients_reach_the_env() -> None:
    env = gym.make("rolah/HopperAdv-v5", mass_coef=1.5, friction_coef=0.5).unwrapped
    nominal = gym.make("Hopper-v5").unwrapped
    model = env.env.model  # type: ignore[attr-defined]
    np.testing.assert_allclose(model.body_mass, nominal.model.body_mass * 1.5)  # type: ignore[attr-defined]
    np.testing.assert_allclose(model.geom_friction, nominal.model.geom_friction * 0.5)  # type: ignore[attr-defined]


@pytest.fixture(scope="module")
def worst_adversary(checkpoint: str, tmp_path_factory: pytest.TempPathFactory) -> str:
    """The worst adversary an evaluation of `checkpoint` trained (worst_adversary.pt)."""
    from worker.rl.evaluation import evaluate_checkpoint

    out = tmp_path_factory.mktemp("eval")
    spec = {
        "episodes": 1,
        "grid": None,
        "noise": 0.0,
        "random_adversary": False,
        "own_herd": False,
        "worst_adversary_seeds": 2,
        "worst_adversary_iterations": 2,
        "worst_adversary_batch_size": 200,
    }
    results = evaluate_checkpoint(checkpoint, spec, str(out))
    return str(out / results["disturbances"]["worst_adversary"]["archive"])


def test_the_evaluations_worst_adversary_is_the_envs_adversary(worst_adversary: str) -> None:
    from worker.rl.adversary_archive import load_adversary

    saved = load_adversary(worst_adversary)
    env = gym.make("rolah/HopperAdv-v5", adversary_checkpoint=worst_adversary)
    assert env.unwrapped.bodies == ("foot",)  # type: ignore[attr-defined]
    assert env.unwrapped.force_bound == saved.force_bound == 5.0  # type: ignore[attr-defined]
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(30):
        x = torch.from_numpy(saved.normalizer.normalize(obs[None]))
        with torch.no_grad():
            expected = np.clip(saved.policy.mean(x).numpy()[0], -1, 1) * saved.force_bound
        action = rng.uniform(-1, 1, size=3).astype(np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        np.testing.assert_allclose(np.ravel(info["adversary_force"]), expected, rtol=1e-6)
        if terminated or truncated:
            obs, _ = env.reset()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env.unwrapped)
    with pytest.raises(ValueError, match="adversary_index"):
        gym.make("rolah/HopperAdv-v5", adversary_checkpoint=worst_adversary, adversary_index=1)
    with pytest.raises(ValueError, match="an adversary of Hopper-v5"):
        gym.make("rolah/Walker2dAdv-v5", adversary_checkpoint=worst_adversary)
