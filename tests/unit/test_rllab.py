"""trpo_preset="rllab": rllab's LinearFeatureBaseline, its TRPO settings, raw observations and
every training collection from a reset (docs/rl-core.md, deviations)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from tests.helpers.learning import assert_learns, learning_config
from worker.rl.batches import aged_batch
from worker.rl.config import ConfigError, TrainConfig
from worker.rl.estimators import step_ages
from worker.rl.networks import GaussianMLPPolicy, LinearFeatureBaseline, ValueMLP, ridge_fit
from worker.rl.optim import TRPO, GaussianFisher, make_optimizer
from worker.rl.trainer import HerdTrainer
from worker.rl.trajectories import CollectRequest, HerdWeights, Rollout

OBS_DIM = 5


def tiny(method: str = "rolah", **kw: Any) -> TrainConfig:
    """test_trainer's tiny run under the rllab preset."""
    base = dict(herd_size=3, batch_size=300, adversary_batch_size=150, horizon=1000, seed=5)
    return tiny_config(method, **{**base, "trpo_preset": "rllab", **kw})


def _design(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-3.0, 3.0, (n, OBS_DIM))
    ages = rng.integers(0, 1000, n)
    return obs, ages


# --- the linear feature baseline ---------------------------------------------------------


def test_features_are_rllabs() -> None:
    baseline = LinearFeatureBaseline(2)
    obs = np.array([[0.5, -20.0], [3.0, 12.0]])
    got = baseline.features(obs, np.array([0, 250]))
    o = np.clip(obs, -10, 10)  # rllab clips the observations at 10
    t = np.array([[0.0], [2.5]])  # the episode age / 100
    want = np.concatenate([o, o**2, t, t**2, t**3, np.ones((2, 1))], axis=1)
    np.testing.assert_array_equal(got, want)
    assert baseline.coeffs.shape == (2 * 2 + 4,) and baseline.coeffs.dtype == torch.float64
    np.testing.assert_array_equal(baseline.predict(obs, np.array([0, 250])), [0.0, 0.0])


def test_fit_recovers_an_exact_linear_function_of_the_features() -> None:
    obs, ages = _design(3000, 0)
    baseline = LinearFeatureBaseline(OBS_DIM)
    true = np.random.default_rng(1).normal(size=2 * OBS_DIM + 4)
    returns = baseline.features(obs, ages) @ true
    before, after = baseline.fit(obs, ages, returns)
    assert baseline.last_reg_coeff == 1e-5  # no escalation on a full-rank design
    np.testing.assert_allclose(baseline.coeffs.numpy(), true, rtol=0, atol=1e-6)
    np.testing.assert_allclose(baseline.predict(obs, ages), returns, rtol=0, atol=1e-6)
    assert after < 1e-10 < before


def test_predictions_equal_a_direct_least_squares_solve() -> None:
    obs, ages = _design(2000, 2)
    baseline = LinearFeatureBaseline(OBS_DIM)
    x = baseline.features(obs, ages)
    returns = np.sin(obs).sum(1) * 50.0 + 0.3 * ages + np.random.default_rng(3).normal(size=2000)
    baseline.fit(obs, ages, returns)
    got = baseline.predict(obs, ages)
    # rllab's own line: lstsq on the ridge system, reg_coeff 1e-5
    ridge = np.linalg.lstsq(x.T @ x + 1e-5 * np.identity(x.shape[1]), x.T @ returns, rcond=None)
    np.testing.assert_allclose(got, x @ ridge[0], rtol=1e-9, atol=1e-9)
    # and the plain least-squares fit (the ridge is negligible here)
    plain = np.linalg.lstsq(x, returns, rcond=None)[0]
    np.testing.assert_allclose(got, x @ plain, rtol=0, atol=1e-6 * np.abs(returns).max())


def test_reg_coeff_escalates_while_the_solve_is_not_finite() -> None:
    # Two identical columns of 5e5: X^T X has entries 1e12 (ulp 1.2e-4), next to which 1e-5
    # is lost in rounding (the system is exactly singular in float64); 1e-4 is not.
    x = np.full((4, 2), 5e5)
    gram = x.T @ x
    assert gram[0, 0] + 1e-5 == gram[0, 0] and gram[0, 0] + 1e-4 != gram[0, 0]
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(gram + 1e-5 * np.identity(2), x.T @ x[:, 0])
    coeffs, reg = ridge_fit(x, x[:, 0], 1e-5)
    assert reg == pytest.approx(1e-4, rel=1e-12)
    assert coeffs is not None and np.all(np.isfinite(coeffs))
    # rllab's five tries (1e-5 .. 1e-1), all failing: nothing, and the baseline keeps its fit
    assert ridge_fit(np.full((3, 2), np.nan), np.ones(3), 1e-5) == (None, pytest.approx(1e-1))
    baseline = LinearFeatureBaseline(1)
    baseline.fit(np.zeros((4, 1)), np.arange(4), np.arange(4.0))
    kept = baseline.coeffs.clone()
    baseline.fit(np.zeros((4, 1)), np.arange(4), np.array([1.0, np.nan, 0.0, 0.0]))
    assert torch.equal(baseline.coeffs, kept)


def test_a_rank_deficient_design_is_solved_by_the_ridge() -> None:
    """All observations 0 (obs and obs^2 columns zero): X^T X is singular, X^T X + 1e-5 I not."""
    baseline = LinearFeatureBaseline(OBS_DIM)
    ages = np.arange(200)
    returns = 5.0 - 0.01 * ages
    baseline.fit(np.zeros((200, OBS_DIM)), ages, returns)
    assert baseline.last_reg_coeff == 1e-5
    np.testing.assert_allclose(
        baseline.predict(np.zeros((200, OBS_DIM)), ages), returns, rtol=0, atol=1e-4
    )


def test_linear_returns_end_at_the_horizon_and_bootstrap_the_cut() -> None:
    """rllab's paths: reaching H ends the path (value 0 after it); the collection's cut is
    bootstrapped with the baseline at (s', age + 1); targets are discounted returns."""
    gamma = 0.9
    baseline = LinearFeatureBaseline(1)
    # V = 2 + 100 * (t/100): 2 + age
    baseline.coeffs.copy_(torch.tensor([0.0, 0.0, 100.0, 0.0, 0.0, 2.0], dtype=torch.float64))
    T = 5  # one episode of H = 3 steps (truncated at t = 2), then 2 steps cut at the end
    rollout = Rollout(
        adversary=np.array([-1]),
        episode_returns=[[3.0]],
        episode_lengths=[[3]],
        partial_returns=np.array([2.0]),
        partial_lengths=np.array([2]),
        obs=np.zeros((T, 1, 1), np.float32),
        rewards=np.ones((T, 1)),
        terminated=np.zeros((T, 1), bool),
        truncated=np.array([[False], [False], [True], [False], [False]]),
        final_obs=np.zeros((T, 1, 1), np.float32),
        norm=(np.zeros(1, np.float32), np.ones(1, np.float32), math.inf),
    )
    actions = np.zeros((T, 1, 1), np.float32)
    batch, ages = aged_batch(rollout, actions, baseline, 1.0, gamma, 0.5)
    np.testing.assert_array_equal(ages, [0, 1, 2, 0, 1])
    v_cut = 2.0 + 2.0  # the baseline at the cut's s', age 2
    want = [
        1 + gamma + gamma**2,
        1 + gamma,
        1.0,
        1 + gamma * (1 + gamma * v_cut),
        1 + gamma * v_cut,
    ]
    np.testing.assert_allclose(batch.returns.numpy(), want, rtol=1e-6)
    values = 2.0 + ages
    nxt = [values[1], values[2], 0.0, values[4], v_cut]
    delta = 1.0 + gamma * np.array(nxt) - values
    lam = gamma * 0.5
    adv = [
        delta[0] + lam * delta[1] + lam**2 * delta[2],
        delta[1] + lam * delta[2],
        delta[2],
        delta[3] + lam * delta[4],
        delta[4],
    ]
    np.testing.assert_allclose(batch.advantages.numpy(), adv, rtol=1e-6)


# --- the preset in the trainer -----------------------------------------------------------


def test_the_presets_trpo_is_rllabs_for_agent_and_every_adversary() -> None:
    with HerdTrainer(tiny()) as trainer:
        opts = [trainer.agent_opt, *trainer.herd_opts]
        critics = [trainer.agent_value, *trainer.herd_values]
        obs = torch.randn(2000, trainer.task.obs_dim)
        for opt, critic in zip(opts, critics, strict=True):
            assert isinstance(opt, TRPO) and isinstance(critic, LinearFeatureBaseline)
            assert opt.value_fn is critic and opt.critic_optim is None
            assert opt.cfg.cg_damping == 1e-5 and opt.cfg.fisher_subsample == 1.0
            assert opt._fisher_obs(obs) is obs  # the whole batch, no subsample drawn
            fisher = opt._fisher(obs)
            assert isinstance(fisher, GaussianFisher) and fisher.damping == 1e-5
            assert opt.cfg.max_kl == trainer.config.max_kl
    with HerdTrainer(tiny(trpo_preset="default")) as default:
        opt = default.agent_opt
        assert isinstance(opt, TRPO) and isinstance(default.agent_value, ValueMLP)
        assert (opt.cfg.cg_damping, opt.cfg.fisher_subsample) == (0.1, 0.2)
        assert opt._fisher_obs(obs).shape[0] == 400


def test_the_preset_is_trpos() -> None:
    with pytest.raises(ConfigError) as err:
        tiny(optimizer="ppo").validate()
    assert err.value.field == "trpo_preset"
    with pytest.raises(ConfigError):
        make_optimizer("ppo", GaussianMLPPolicy(3, 1, (4,)), LinearFeatureBaseline(3), tiny(), 0)


def _spy_collections(trainer: HerdTrainer, monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    seen: list[tuple[CollectRequest, Rollout]] = []
    collect = trainer._collect

    def spy(req: CollectRequest, timings: dict[str, float]) -> Rollout:
        seen.append((req, collect(req, timings)))
        return seen[-1][1]

    monkeypatch.setattr(trainer, "_collect", spy)
    return seen


@pytest.mark.parametrize("method", ["rolah", "rap", "none"])
def test_every_training_collection_starts_every_env_fresh(
    method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with HerdTrainer(tiny(method, horizon=1000)) as trainer:
        seen = _spy_collections(trainer, monkeypatch)
        for _ in range(3):
            trainer.run_iteration()
    assert len(seen) >= 3
    for req, rollout in seen:
        assert req.fresh_start
        ages = step_ages(rollout)
        assert np.all(ages[0] == 0), ages[0]  # every env at its episode's first step


def test_default_preset_carries_episodes_over(monkeypatch: pytest.MonkeyPatch) -> None:
    """The contrast: without the preset an episode runs on into the next collection."""
    with HerdTrainer(tiny("none", trpo_preset="default", horizon=1000)) as trainer:
        seen = _spy_collections(trainer, monkeypatch)
        for _ in range(3):
            trainer.run_iteration()
    assert not any(req.fresh_start for req, _ in seen)
    assert any(np.any(step_ages(rollout)[0] > 0) for _, rollout in seen[1:])


def test_the_normalizer_stays_the_identity() -> None:
    with HerdTrainer(tiny()) as trainer:
        for _ in range(2):
            trainer.run_iteration()
        norm = trainer.normalizer
        weights = HerdWeights.pack(norm, trainer.agent, trainer.herd)
        rollout = trainer.engine.collect(trainer._request([trainer.m], 20), weights)
    assert norm.count == 0.0 and norm.clip == math.inf
    np.testing.assert_array_equal(norm.mean, 0.0)
    np.testing.assert_array_equal(norm.var, 1.0)
    np.testing.assert_array_equal(weights.obs_mean, 0.0)
    np.testing.assert_array_equal(weights.obs_inv_std, 1.0)  # exactly: raw observations
    assert rollout.obs is not None and np.abs(rollout.obs).max() > 0
    np.testing.assert_array_equal(rollout.normalized(rollout.obs), rollout.obs)


def test_short_hopper_run_improves_the_return_with_rllabs_trpo() -> None:
    assert_learns(learning_config("none", trpo_preset="rllab"))


def test_trpo_with_a_linear_baseline_saves_no_critic_optimizer() -> None:
    with HerdTrainer(tiny("none")) as trainer:
        trainer.run_iteration()
        state = trainer.agent_opt.state_dict()
        assert isinstance(trainer.agent_value, LinearFeatureBaseline)
        stats_fit = trainer.agent_value.last_fit
    assert state["critic_optim"] is None
    assert all(math.isfinite(v) for v in stats_fit) and stats_fit[1] <= stats_fit[0]
    with (
        HerdTrainer(tiny("none", trpo_preset="default")) as default,
        pytest.raises(ValueError, match="critic"),
    ):
        default.agent_opt.load_state_dict(state)
