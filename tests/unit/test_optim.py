"""TRPO and PPO: the analytic Fisher, the trust region, the direction of the step, resume."""

from __future__ import annotations

import copy
import io
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
from torch.nn.utils import parameters_to_vector

from worker.rl.config import ConfigError, TrainConfig
from worker.rl.networks import GaussianMLPPolicy, ValueMLP, gaussian_kl
from worker.rl.optim import (
    PPO,
    TRPO,
    GaussianFisher,
    PolicyBatch,
    PPOConfig,
    TRPOConfig,
    UpdateStats,
    _snapshot,
    conjugate_gradient,
    fisher_vector_product_autograd,
    make_optimizer,
    normalize_advantages,
)

AdvFn = Callable[[torch.Tensor], torch.Tensor]


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Small networks: one thread is as fast, and a busy machine cannot stall it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _nets(
    seed: int, obs_dim: int = 4, act_dim: int = 2, hidden: tuple[int, ...] = (32, 32)
) -> tuple[GaussianMLPPolicy, ValueMLP]:
    torch.manual_seed(seed)
    return GaussianMLPPolicy(obs_dim, act_dim, hidden, init_log_std=-0.5), ValueMLP(obs_dim, hidden)


def _batch(policy: GaussianMLPPolicy, n: int, seed: int, adv_fn: AdvFn) -> PolicyBatch:
    """Actions sampled from the policy; adv_fn maps the action noise a - mu to advantages."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, policy.obs_dim, generator=g)
    with torch.no_grad():
        mean = policy.mean(obs)
        noise = torch.exp(policy.log_std) * torch.randn(n, policy.act_dim, generator=g)
    returns = 3.0 * torch.randn(n, generator=g) + 1.0
    return PolicyBatch(obs, mean + noise, adv_fn(noise), returns)


def _linear_adv(noise: torch.Tensor) -> torch.Tensor:
    return 5.0 * noise[:, 0] - 2.0 * noise[:, 1] + 1.0  # raw scale: the optimizer normalizes


def _surrogate(policy: GaussianMLPPolicy, old: GaussianMLPPolicy, batch: PolicyBatch) -> float:
    adv = normalize_advantages(batch.advantages)
    with torch.no_grad():
        ratio = torch.exp(
            policy.log_prob(batch.obs, batch.actions) - old.log_prob(batch.obs, batch.actions)
        )
        return (ratio * adv).mean().item()


def _mean_kl(old: GaussianMLPPolicy, new: GaussianMLPPolicy, obs: torch.Tensor) -> float:
    with torch.no_grad():
        kl = gaussian_kl(old.mean(obs), old.log_std, new.mean(obs), new.log_std)
        return kl.mean().item()


# ---------------------------------------------------------------- Fisher


@pytest.mark.parametrize("hidden", [(8, 7), (6,)])
def test_analytic_fvp_equals_autograd_double_backprop(hidden: tuple[int, ...]) -> None:
    policy, _ = _nets(0, obs_dim=5, act_dim=3, hidden=hidden)
    policy = policy.double()
    with torch.no_grad():  # off the init: a non-trivial mean and unequal sigmas
        for p in policy.parameters():
            p.add_(0.5 * torch.randn_like(p))
    obs = torch.randn(40, 5, dtype=torch.float64)
    n_params = sum(p.numel() for p in policy.parameters())
    fisher = GaussianFisher(policy, obs, damping=0.1)
    for _ in range(3):
        v = torch.randn(n_params, dtype=torch.float64)
        analytic = fisher(v)
        reference = fisher_vector_product_autograd(policy, obs, v, damping=0.1)
        torch.testing.assert_close(analytic, reference, rtol=1e-10, atol=1e-12)
        # log_std is the first block of the flat vector: F's block there is 2 I.
        torch.testing.assert_close(analytic[:3], 2.1 * v[:3], rtol=1e-12, atol=1e-12)


def test_log_std_is_first_in_the_flat_vector() -> None:
    policy, _ = _nets(0)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([0.25, -0.75]))
    flat = parameters_to_vector(policy.parameters())
    assert flat[:2].tolist() == [0.25, -0.75]


def test_conjugate_gradient_solves_spd_system() -> None:
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 6, generator=g, dtype=torch.float64)
    spd = a @ a.t() + 6.0 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=g, dtype=torch.float64)
    x = conjugate_gradient(lambda v: spd @ v, b, iters=12)
    torch.testing.assert_close(spd @ x, b, rtol=1e-8, atol=1e-8)


# ---------------------------------------------------------------- TRPO


def test_trpo_step_stays_in_trust_region_and_improves_surrogate() -> None:
    policy, value_fn = _nets(1)
    batch = _batch(policy, 1000, seed=2, adv_fn=_linear_adv)
    old = copy.deepcopy(policy)
    trpo = TRPO(policy, value_fn, TRPOConfig(max_kl=0.01), seed=0)
    stats = trpo.update(batch)
    kl = _mean_kl(old, policy, batch.obs)
    assert 0.002 < kl <= 0.01 * (1 + 1e-5)  # moved, but within the trust region
    assert stats.kl == pytest.approx(kl, rel=1e-4)
    gain = _surrogate(policy, old, batch) - _surrogate(old, old, batch)
    assert gain > 0.01
    assert stats.surrogate_gain == pytest.approx(gain, rel=1e-3)
    assert 0 <= stats.backtracks < 15
    assert stats.value_loss < stats.value_loss_before
    # The first action dimension's advantage grows with a: its mean moved up.
    with torch.no_grad():
        assert (policy.mean(batch.obs) - old.mean(batch.obs))[:, 0].mean() > 0


@pytest.mark.parametrize("fill", [0.0, 3.0])
def test_trpo_does_not_move_without_advantage(fill: float) -> None:
    policy, value_fn = _nets(1)
    batch = _batch(policy, 600, seed=3, adv_fn=lambda noise: torch.full((noise.shape[0],), fill))
    before = parameters_to_vector(policy.parameters()).clone()
    stats = TRPO(policy, value_fn, TRPOConfig(), seed=0).update(batch)
    assert torch.equal(parameters_to_vector(policy.parameters()), before)
    assert stats.kl == 0.0 and stats.surrogate_gain == 0.0
    assert stats.backtracks == TRPOConfig().max_backtracks


@pytest.mark.parametrize("scale", [-1e-3, 1e4])
def test_trpo_line_search_rejects_downhill_and_oversized_steps(scale: float) -> None:
    """A step against the gradient never improves; a huge one never fits the region."""
    policy, value_fn = _nets(1)
    batch = _batch(policy, 600, seed=4, adv_fn=_linear_adv)
    trpo = TRPO(policy, value_fn, TRPOConfig(), seed=0)
    adv = normalize_advantages(batch.advantages)
    old = _snapshot(policy, batch)
    surr = (torch.exp(policy.log_prob(batch.obs, batch.actions) - old.logp) * adv).mean()
    g = torch.cat([t.reshape(-1) for t in torch.autograd.grad(surr, list(policy.parameters()))])
    before = parameters_to_vector(policy.parameters()).detach().clone()
    kl, gain, backtracks = trpo._line_search(batch, adv, old, scale * g, surr.item())
    assert (kl, gain, backtracks) == (0.0, 0.0, 15)
    assert torch.equal(parameters_to_vector(policy.parameters()), before)


def test_trpo_fisher_subsample_size() -> None:
    policy, value_fn = _nets(0)
    trpo = TRPO(policy, value_fn, TRPOConfig(fisher_subsample=0.2), seed=0)
    for n, k in [(4000, 800), (1000, 256), (100, 100)]:
        assert trpo._fisher_obs(torch.randn(n, 4)).shape == (k, 4)


def test_trpo_float64_policy() -> None:
    policy, value_fn = _nets(4)
    batch = _batch(policy, 400, seed=5, adv_fn=_linear_adv)  # float32 batch, cast inside
    policy, value_fn = policy.double(), value_fn.double()
    stats = TRPO(policy, value_fn, TRPOConfig(), seed=0).update(batch)
    assert 0.0 < stats.kl <= 0.01 and stats.surrogate_gain > 0.0


# ---------------------------------------------------------------- PPO


def test_ppo_moves_mean_toward_positive_advantage() -> None:
    policy, value_fn = _nets(2, obs_dim=3, act_dim=1)
    with torch.no_grad():  # mean about 0: adv = +1 for a > 0, -1 otherwise
        g = torch.Generator().manual_seed(7)
        obs = torch.randn(2048, 3, generator=g)
        mean_before = policy.mean(obs)
        actions = mean_before + torch.exp(policy.log_std) * torch.randn(2048, 1, generator=g)
    adv = torch.where(actions[:, 0] > 0, 1.0, -1.0)
    batch = PolicyBatch(obs, actions, adv, torch.zeros(2048))
    old = copy.deepcopy(policy)
    ppo = PPO(policy, value_fn, PPOConfig(), seed=0)
    stats = ppo.update(batch)
    with torch.no_grad():
        shift = policy.mean(obs) - mean_before
        assert shift.mean() > 0.025  # about 0.05 at these settings
    norm_adv = normalize_advantages(adv)
    with torch.no_grad():
        ratio = torch.exp(policy.log_prob(obs, actions) - old.log_prob(obs, actions))
        clipped = torch.minimum(ratio * norm_adv, ratio.clamp(0.8, 1.2) * norm_adv).mean()
    assert clipped.item() > norm_adv.mean().item() + 0.01  # objective at the old policy
    assert stats.surrogate_gain == pytest.approx(clipped.item() - norm_adv.mean().item(), rel=1e-4)
    assert stats.kl == pytest.approx(_mean_kl(old, policy, obs), rel=1e-4)
    assert stats.backtracks == -1


def test_ppo_target_kl_stops_early() -> None:
    policy, value_fn = _nets(3)
    batch = _batch(policy, 512, seed=1, adv_fn=_linear_adv)
    ppo = PPO(policy, value_fn, PPOConfig(epochs=10, minibatch=256, target_kl=1e-9), seed=0)
    ppo.update(batch)
    steps = [s["step"] for s in ppo.policy_optim.state_dict()["state"].values()]
    assert all(int(s) == 2 for s in steps)  # one epoch of two minibatches
    critic_steps = [s["step"] for s in ppo.critic_optim.state_dict()["state"].values()]
    assert all(int(s) == 20 for s in critic_steps)  # the critic still runs every epoch


# ---------------------------------------------------------------- resume and factory


def _make(name: str, seed: int) -> TRPO | PPO:
    policy, value_fn = _nets(seed)
    if name == "trpo":
        return TRPO(policy, value_fn, TRPOConfig(), seed=11)
    return PPO(policy, value_fn, PPOConfig(epochs=2, minibatch=128), seed=11)


def _params(opt: TRPO | PPO) -> torch.Tensor:
    nets = [*opt.policy.parameters(), *opt.value_fn.parameters()]
    return parameters_to_vector(nets).detach().clone()


def _roundtrip(opt: TRPO | PPO) -> dict[str, Any]:
    state = {
        "policy": opt.policy.state_dict(),
        "value_fn": opt.value_fn.state_dict(),
        "optimizer": opt.state_dict(),
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


@pytest.mark.parametrize("name", ["trpo", "ppo"])
def test_resume_from_state_dict_is_bit_exact(name: str) -> None:
    reference = _make(name, seed=0)
    b1 = _batch(reference.policy, 1000, seed=1, adv_fn=_linear_adv)
    b2 = _batch(reference.policy, 1000, seed=2, adv_fn=_linear_adv)
    reference.update(b1)
    reference.update(b2)

    interrupted = _make(name, seed=0)
    interrupted.update(b1)
    saved = _roundtrip(interrupted)
    resumed, fresh = _make(name, seed=5), _make(name, seed=5)  # other weights: all must load
    for opt, with_optimizer in ((resumed, True), (fresh, False)):
        opt.policy.load_state_dict(saved["policy"])
        opt.value_fn.load_state_dict(saved["value_fn"])
        if with_optimizer:
            opt.load_state_dict(saved["optimizer"])
    resumed.update(b2)
    fresh.update(b2)
    assert torch.equal(_params(resumed), _params(reference))
    assert not torch.equal(_params(fresh), _params(reference))  # the state matters


def test_load_rejects_other_algorithm_state() -> None:
    with pytest.raises(ValueError, match="trpo"):
        _make("ppo", 0).load_state_dict(_make("trpo", 0).state_dict())


def test_make_optimizer_uses_train_config() -> None:
    policy, value_fn = _nets(0)
    cfg = TrainConfig(max_kl=0.02, ppo_clip=0.3, ppo_epochs=3, ppo_minibatch=64, ppo_lr=1e-4)
    trpo = make_optimizer("trpo", policy, value_fn, cfg, seed=0)
    assert isinstance(trpo, TRPO) and trpo.cfg.max_kl == 0.02
    ppo = make_optimizer("ppo", policy, value_fn, cfg, seed=0)
    assert isinstance(ppo, PPO)
    assert (ppo.cfg.clip, ppo.cfg.epochs, ppo.cfg.minibatch, ppo.cfg.lr) == (0.3, 3, 64, 1e-4)
    with pytest.raises(ConfigError) as err:
        make_optimizer("sgd", policy, value_fn, cfg, seed=0)
    assert err.value.field == "optimizer"


def test_update_stats_to_dict() -> None:
    stats = UpdateStats(0.01, 1.5, -0.0, 0.2, 3.0, 4.0, 2)
    assert stats.to_dict() == {
        "kl": 0.01,
        "entropy": 1.5,
        "policy_loss": -0.0,
        "surrogate_gain": 0.2,
        "value_loss": 3.0,
        "value_loss_before": 4.0,
        "backtracks": 2,
    }
