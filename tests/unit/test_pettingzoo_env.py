"""The two-player PettingZoo env: the API test, equality with gymnasium's env, zero-sum, bound."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from worker.rl.pettingzoo_env import ADVERSARY, PROTAGONIST, parallel_env

ENV_IDS = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pettingzoo_parallel_api_test_passes(env_id: str) -> None:
    env = parallel_env(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the test's own complaints are warnings: fail on them
        parallel_api_test(env, num_cycles=200)


def test_silent_adversary_equals_gymnasium_bit_for_bit() -> None:
    ours = parallel_env("Hopper-v5")
    theirs = gym.make("Hopper-v5")
    assert ours.observation_space(PROTAGONIST) == theirs.observation_space
    assert ours.action_space(PROTAGONIST) == theirs.action_space
    rng = np.random.default_rng(3)
    obs, infos = ours.reset(seed=7)
    obs2, _ = theirs.reset(seed=7)
    assert np.array_equal(obs[PROTAGONIST], obs2) and np.array_equal(obs[ADVERSARY], obs2)
    assert set(infos) == {PROTAGONIST, ADVERSARY}
    zero = np.zeros(2 * len(ours.bodies))
    resets = 0
    for _ in range(100):
        action = rng.uniform(-1, 1, size=theirs.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, infos = ours.step({PROTAGONIST: action, ADVERSARY: zero})
        obs2, r2, t2, u2, _ = theirs.step(action)
        assert np.array_equal(obs[PROTAGONIST], obs2)
        assert obs[PROTAGONIST].dtype == obs2.dtype == np.float64
        assert (rew[PROTAGONIST], term[PROTAGONIST], trunc[PROTAGONIST]) == (r2, t2, u2)
        assert not infos[PROTAGONIST]["adversary_force"].any()
        if t2 or u2:
            assert ours.agents == []
            resets += 1
            obs, _ = ours.reset(seed=100 + resets)
            obs2, _ = theirs.reset(seed=100 + resets)
            assert np.array_equal(obs[PROTAGONIST], obs2)
    assert resets >= 1  # the random protagonist falls: the comparison spans an episode end


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rewards_opposite_together_done_forces_bounded(env_id: str) -> None:
    bound = 2.5
    env = parallel_env(env_id, force_bound=bound, max_steps=60)
    n_bodies = len(env.bodies)
    assert env.action_space(ADVERSARY).shape == (2 * n_bodies,)
    env.action_space(PROTAGONIST).seed(0)
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    pushed = False
    since_reset = 0
    for _ in range(200):
        # the adversary also tries beyond [-1, 1]: it is clipped to the bound
        adv = rng.uniform(-3, 3, size=2 * n_bodies)
        _, rew, term, trunc, infos = env.step(
            {PROTAGONIST: env.action_space(PROTAGONIST).sample(), ADVERSARY: adv}
        )
        assert rew[ADVERSARY] == -rew[PROTAGONIST]
        assert term[PROTAGONIST] == term[ADVERSARY] and trunc[PROTAGONIST] == trunc[ADVERSARY]
        force = infos[ADVERSARY]["adversary_force"]
        assert np.array_equal(force, infos[PROTAGONIST]["adversary_force"])
        assert force.shape == (2 * n_bodies,) and np.abs(force).max() <= bound
        assert np.array_equal(force, np.clip(adv, -1, 1) * bound)
        pushed |= bool(np.abs(force).max() == bound)
        since_reset += 1
        assert trunc[PROTAGONIST] == (since_reset == 60)
        if term[PROTAGONIST] or trunc[PROTAGONIST]:
            assert env.agents == []
            if trunc[PROTAGONIST]:
                break
            env.reset()
            since_reset = 0
    assert pushed and trunc[PROTAGONIST]


def test_truncates_at_1000_steps_by_default() -> None:
    env = parallel_env("HalfCheetah-v5")  # never terminates
    env.reset(seed=0)
    act: dict[str, np.ndarray] = {
        PROTAGONIST: np.zeros(6, dtype=np.float32),
        ADVERSARY: np.zeros(6),
    }
    for i in range(1000):
        _, _, term, trunc, _ = env.step(act)
        assert not term[PROTAGONIST]
        assert trunc[PROTAGONIST] == trunc[ADVERSARY] == (i == 999)
    assert env.agents == []


def test_the_adversary_pushes() -> None:
    def run(adv_scale: float) -> np.ndarray:
        env = parallel_env("Walker2d-v5")
        obs, _ = env.reset(seed=4)
        adv = np.full(2 * len(env.bodies), adv_scale)
        for _ in range(10):
            act: dict[str, np.ndarray] = {
                PROTAGONIST: np.zeros(6, dtype=np.float32),
                ADVERSARY: adv,
            }
            obs, *_ = env.step(act)
        return obs[PROTAGONIST]

    assert np.array_equal(run(0.0), run(0.0))
    assert not np.array_equal(run(0.0), run(1.0))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"force_bound": -1.0}, "force_bound"),
        ({"mass_coef": 0.0}, "mass_coef"),
        ({"friction_coef": float("nan")}, "friction_coef"),
        ({"mass_body": "nose"}, "mass_body"),
        ({"adversary_bodies": ["wing"]}, "adversary_bodies"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_steps": 2.5}, "max_steps"),
        ({"render_mode": "human"}, "render_mode"),
        ({"adversary": "random"}, "adversary"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_kwargs_refused_by_name(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        parallel_env("Hopper-v5", **kwargs)


def test_bad_env_id_refused() -> None:
    with pytest.raises(ValueError, match="env_id"):
        parallel_env("Ant-v5")


def test_defaults_are_the_gymnasium_envs() -> None:
    env = parallel_env("Walker2d-v5")
    assert env.bodies == ("foot", "foot_left") and env.force_bound == 5.0
    assert env.max_steps == 1000 and env.render_mode is None
    assert env.observation_space(ADVERSARY).dtype == np.float64
    assert env.possible_agents == [PROTAGONIST, ADVERSARY]
