"""The adversarial envs: gymnasium equality with a silent adversary, forces, physics scaling."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from worker.rl.envs import ENV_SPECS, AdversarialEnv, Physics, build_model

ENV_IDS = sorted(ENV_SPECS)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_silent_adversary_equals_gymnasium_bit_for_bit(env_id: str) -> None:
    ours = AdversarialEnv(env_id)
    theirs = gym.make(env_id).unwrapped
    rng = np.random.default_rng(7)
    for seed in (0, 123):
        obs_ours = ours.reset(seed=seed)
        obs_theirs, _ = theirs.reset(seed=seed)
        assert np.array_equal(obs_ours, obs_theirs)
        for _ in range(300):
            action = rng.uniform(-1, 1, size=theirs.action_space.shape)
            o1, r1, t1 = ours.step(action, adversary_action=None)
            o2, r2, t2, _, _ = theirs.step(action)
            assert np.array_equal(o1, o2)
            assert r1 == r2
            assert t1 == t2
            if t2:
                break


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_constant_push_moves_torso_in_pushed_direction(direction: float) -> None:
    def torso_x_velocity(push: float | None) -> float:
        env = AdversarialEnv("Hopper-v5", max_force=5.0, adv_fraction=1.0)
        env.reset(seed=3)
        adv = None if push is None else np.array([push, 0.0])
        for _ in range(10):
            env.step(np.zeros(3), adv)
        return float(env.data.qvel[0])

    pushed, free = torso_x_velocity(direction), torso_x_velocity(None)
    assert (pushed - free) * direction > 0.05


def test_force_is_cleared_after_each_step() -> None:
    env = AdversarialEnv("Walker2d-v5", bodies="feet")
    env.reset(seed=0)
    env.step(np.zeros(6), np.ones(4))
    assert not env.data.xfrc_applied.any()
    assert env.adversary_dim == 4


def test_physics_coefficients_reach_the_model() -> None:
    nominal = build_model("Hopper-v5")
    heavy = build_model("Hopper-v5", Physics(mass_coef=1.5, friction_coef=0.5))
    np.testing.assert_allclose(heavy.body_mass, nominal.body_mass * 1.5)
    np.testing.assert_allclose(heavy.geom_friction, nominal.geom_friction * 0.5)
    torso_only = build_model("Hopper-v5", Physics(mass_coef=2.0, mass_body="torso"))
    ratio = torso_only.body_mass[1:] / nominal.body_mass[1:]
    np.testing.assert_allclose(ratio, [2.0, 1.0, 1.0, 1.0])


def test_unknown_body_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown bodies"):
        AdversarialEnv("Hopper-v5", bodies=("wing",))
