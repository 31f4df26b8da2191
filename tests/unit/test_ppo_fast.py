"""PPO's hand-derived minibatch steps (worker/rl/ppo_kernels.py) against autograd and torch.optim.

Each gradient is compared with autograd's on random batches for several
architectures, the clipped region and the grad-norm clip included; the Adam
step with torch's fused Adam bit for bit; whole updates with the autograd
reference update (PPO as it was written with autograd and torch.optim.Adam).
"""

from __future__ import annotations

import copy
import io
from collections.abc import Iterator
from typing import Any

import pytest
import torch
from torch import nn
from torch.nn.utils import parameters_to_vector

from tests.helpers.learning import assert_learns, learning_config
from worker.rl.networks import GaussianMLPPolicy, ValueMLP
from worker.rl.optim import (
    PPO,
    PolicyBatch,
    PPOConfig,
    _snapshot,
    fit_value_fn,
    normalize_advantages,
)
from worker.rl.ppo_kernels import ClippedSurrogateGrad, FusedAdam, ValueLossGrad, clip_grad_norm

ARCHITECTURES = [  # (obs_dim, act_dim, hidden sizes)
    (11, 3, (64, 64)),
    (17, 6, (256, 256, 256)),
    (5, 1, (32,)),
    (8, 2, (16, 48, 24)),
]


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _nets(
    obs_dim: int, act_dim: int, hidden: tuple[int, ...], seed: int = 0
) -> tuple[GaussianMLPPolicy, ValueMLP]:
    torch.manual_seed(seed)
    policy = GaussianMLPPolicy(obs_dim, act_dim, hidden, init_log_std=-0.3)
    return policy, ValueMLP(obs_dim, hidden)


def _batch(policy: GaussianMLPPolicy, n: int, seed: int) -> PolicyBatch:
    g = torch.Generator().manual_seed(seed)
    obs = 2.0 * torch.randn(n, policy.obs_dim, generator=g)
    with torch.no_grad():
        noise = torch.exp(policy.log_std) * torch.randn(n, policy.act_dim, generator=g)
        actions = policy.mean(obs) + noise
    adv = 3.0 * noise[:, 0] + torch.randn(n, generator=g) + 0.5
    returns = 5.0 * torch.randn(n, generator=g) + 2.0
    return PolicyBatch(obs, actions, adv, returns)


def _perturb(module: GaussianMLPPolicy | ValueMLP, scale: float, seed: int) -> None:
    """Moves every parameter: the hidden layers by 5 %, the output layer (and log_std) by
    `scale` per unit of the layer's output, so that ratios spread outside the clip range."""
    g = torch.Generator().manual_seed(seed)
    last = module.layers[-1]
    assert isinstance(last, nn.Linear)
    with torch.no_grad():
        for p in module.parameters():
            noise = torch.randn(p.shape, generator=g)
            if p is last.weight:
                p.add_(scale * noise / p.shape[1] ** 0.5)
            elif p is last.bias or p is getattr(module, "log_std", None):
                p.add_(scale * noise)
            else:
                p.add_(0.05 * p.abs().mean() * noise)


def _autograd_clipped_grads(
    policy: GaussianMLPPolicy, batch: PolicyBatch, adv: torch.Tensor, logp_old: torch.Tensor
) -> list[torch.Tensor]:
    ratio = torch.exp(policy.log_prob(batch.obs, batch.actions) - logp_old)
    loss = -torch.minimum(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    return list(torch.autograd.grad(loss, list(policy.parameters())))


def _assert_grads_close(ours: list[torch.Tensor], reference: list[torch.Tensor]) -> None:
    scale = max(g.abs().max().item() for g in reference)
    assert scale > 0
    for g, ref in zip(ours, reference, strict=True):
        torch.testing.assert_close(g, ref, rtol=1e-5, atol=1e-6 * scale)


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_clipped_surrogate_gradient_equals_autograd(arch: tuple[int, int, tuple[int, ...]]) -> None:
    policy, _ = _nets(*arch)
    batch = _batch(policy, 128, seed=1)
    old = _snapshot(policy, batch)
    _perturb(policy, 0.6, seed=2)
    adv = normalize_advantages(batch.advantages)
    with torch.no_grad():
        ratio = torch.exp(policy.log_prob(batch.obs, batch.actions) - old.logp)
    # every region of min(r A, clip(r) A): clipped from above and below, either sign of A
    assert ((ratio > 1.2) & (adv > 0)).any() and ((ratio > 1.2) & (adv < 0)).any()
    assert ((ratio < 0.8) & (adv > 0)).any() and ((ratio < 0.8) & (adv < 0)).any()
    assert ((ratio > 0.8) & (ratio < 1.2)).any()
    with torch.no_grad():
        ours = ClippedSurrogateGrad(policy, 0.2)(batch.obs, batch.actions, adv, old.logp)
    _assert_grads_close(ours, _autograd_clipped_grads(policy, batch, adv, old.logp))


def test_clipped_rows_give_no_gradient() -> None:
    """Rows where the clipped term is the minimum contribute nothing (the objective is flat)."""
    policy, _ = _nets(11, 3, (64, 64))
    batch = _batch(policy, 256, seed=3)
    old = _snapshot(policy, batch)
    _perturb(policy, 0.3, seed=4)
    adv = normalize_advantages(batch.advantages)
    with torch.no_grad():
        ratio = torch.exp(policy.log_prob(batch.obs, batch.actions) - old.logp)
        flat = ((ratio > 1.2) & (adv > 0)) | ((ratio < 0.8) & (adv < 0))
        keep = ~flat
        assert flat.sum() > 10 and keep.sum() > 10
        sub = PolicyBatch(*(t[keep] for t in batch))
        whole = ClippedSurrogateGrad(policy, 0.2)(batch.obs, batch.actions, adv, old.logp)
        whole = [g.clone() * len(adv) for g in whole]  # sums, not means, over the rows
        part = ClippedSurrogateGrad(policy, 0.2)(sub.obs, sub.actions, adv[keep], old.logp[keep])
        part = [g * int(keep.sum()) for g in part]
    _assert_grads_close(whole, part)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_value_loss_gradient_equals_autograd(arch: tuple[int, int, tuple[int, ...]]) -> None:
    _, value_fn = _nets(*arch, seed=5)
    _perturb(value_fn, 0.2, seed=6)
    policy, _ = _nets(*arch)
    batch = _batch(policy, 64, seed=7)
    loss = (value_fn(batch.obs) - batch.returns).pow(2).mean()
    reference = torch.autograd.grad(loss, list(value_fn.parameters()))
    with torch.no_grad():
        ours = ValueLossGrad(value_fn)(batch.obs, batch.returns)
    _assert_grads_close(ours, list(reference))


@pytest.mark.parametrize("max_norm", [1e-3, 0.5, 1e6])
def test_grad_norm_clip_equals_torch(max_norm: float) -> None:
    policy, _ = _nets(17, 6, (256, 256, 256))
    batch = _batch(policy, 64, seed=8)
    old = _snapshot(policy, batch)
    _perturb(policy, 0.2, seed=9)
    adv = normalize_advantages(batch.advantages)
    params = list(policy.parameters())
    for p, g in zip(params, _autograd_clipped_grads(policy, batch, adv, old.logp), strict=True):
        p.grad = g
    norm = nn.utils.clip_grad_norm_(params, max_norm)
    with torch.no_grad():
        grad = ClippedSurrogateGrad(policy, 0.2)
        ours = grad(batch.obs, batch.actions, adv, old.logp)
        clip_grad_norm(grad.flat, max_norm)
    assert (norm > max_norm) == (max_norm < 1.0)  # both the clipping and the passing case
    _assert_grads_close(ours, [p.grad for p in params if p.grad is not None])


# ---------------------------------------------------------------- Adam


def _random_grads(params: list[torch.Tensor], seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(p.shape, generator=g) for p in params]


def _step_torch(optim: torch.optim.Adam, net: nn.Module, grads: list[torch.Tensor]) -> None:
    for p, g in zip(net.parameters(), grads, strict=True):
        p.grad = g.clone()
    optim.step()


def _same(a: nn.Module, b: nn.Module) -> bool:
    return torch.equal(parameters_to_vector(a.parameters()), parameters_to_vector(b.parameters()))


def test_fused_adam_is_torchs_fused_adam_bit_for_bit() -> None:
    policy, _ = _nets(11, 3, (64, 64))
    twin = copy.deepcopy(policy)
    ours = FusedAdam(list(policy.parameters()), lr=3e-4)
    theirs = torch.optim.Adam(twin.parameters(), lr=3e-4, fused=True)
    for step in range(5):
        grads = _random_grads(list(policy.parameters()), seed=step)
        ours.step(grads)
        for p, g in zip(twin.parameters(), grads, strict=True):
            p.grad = g.clone()
        theirs.step()
    assert _same(policy, twin)


def _saved(state: dict[str, Any]) -> dict[str, Any]:
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_fused_adam_state_loads_both_ways() -> None:
    """A checkpoint's torch.optim.Adam state goes on here, and this state in torch's Adam."""
    policy, _ = _nets(11, 3, (64, 64))
    twin = copy.deepcopy(policy)
    theirs = torch.optim.Adam(twin.parameters(), lr=3e-4, fused=True)
    ours = FusedAdam(list(policy.parameters()), lr=1.0)  # lr comes from the state
    assert ours.state_dict()["state"] == theirs.state_dict()["state"] == {}
    _step_torch(theirs, twin, _random_grads(list(twin.parameters()), 0))
    policy.load_state_dict(twin.state_dict())
    ours.load_state_dict(_saved(theirs.state_dict()))
    assert ours.state_dict()["param_groups"] == theirs.state_dict()["param_groups"]
    grads = _random_grads(list(policy.parameters()), 1)
    ours.step(grads)
    _step_torch(theirs, twin, grads)
    assert _same(policy, twin)
    back = torch.optim.Adam(twin.parameters(), lr=1.0, fused=True)
    back.load_state_dict(_saved(ours.state_dict()))
    grads = _random_grads(list(policy.parameters()), 2)
    ours.step(grads)
    _step_torch(back, twin, grads)
    assert _same(policy, twin)


# ---------------------------------------------------------------- whole updates


class ReferencePPO:
    """PPO's update as written with autograd, torch.optim.Adam and clip_grad_norm_."""

    def __init__(self, policy: GaussianMLPPolicy, value_fn: ValueMLP, cfg: PPOConfig, seed: int):
        self.policy, self.value_fn, self.cfg = policy, value_fn, cfg
        self.generator = torch.Generator().manual_seed(seed)
        self.policy_optim = torch.optim.Adam(policy.parameters(), lr=cfg.lr, fused=True)
        self.critic_optim = torch.optim.Adam(value_fn.parameters(), lr=cfg.vf_lr, fused=True)

    def update(self, batch: PolicyBatch) -> None:
        cfg, params = self.cfg, list(self.policy.parameters())
        adv = normalize_advantages(batch.advantages)
        old = _snapshot(self.policy, batch)
        for _ in range(cfg.epochs):
            for idx in torch.randperm(len(adv), generator=self.generator).split(cfg.minibatch):
                ratio = torch.exp(
                    self.policy.log_prob(batch.obs[idx], batch.actions[idx]) - old.logp[idx]
                )
                clipped = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)
                loss = -torch.minimum(ratio * adv[idx], clipped * adv[idx]).mean()
                self.policy_optim.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.policy_optim.step()
        fit_value_fn(
            self.value_fn, self.critic_optim, batch, cfg.epochs, cfg.minibatch, self.generator
        )


def _both(arch: tuple[int, int, tuple[int, ...]], cfg: PPOConfig) -> tuple[PPO, ReferencePPO]:
    policy, value_fn = _nets(*arch, seed=10)
    ref_policy, ref_value = copy.deepcopy(policy), copy.deepcopy(value_fn)
    return PPO(policy, value_fn, cfg, seed=3), ReferencePPO(ref_policy, ref_value, cfg, seed=3)


def _assert_same_parameters(ours: PPO, ref: ReferencePPO, rtol: float, atol: float) -> None:
    for net, ref_net in ((ours.policy, ref.policy), (ours.value_fn, ref.value_fn)):
        a, b = parameters_to_vector(net.parameters()), parameters_to_vector(ref_net.parameters())
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


@pytest.mark.parametrize(
    ("arch", "n"), [((11, 3, (64, 64)), 2048), ((17, 6, (256, 256, 256)), 512)]
)
def test_update_matches_the_autograd_reference(
    arch: tuple[int, int, tuple[int, ...]], n: int
) -> None:
    cfg = PPOConfig(lr=3e-4, epochs=10, minibatch=64)
    ours, ref = _both(arch, cfg)
    start = parameters_to_vector(ours.policy.parameters()).clone()
    for seed in (11, 12):
        batch = _batch(ours.policy, n, seed)
        ours.update(batch)
        ref.update(batch)
    moved = parameters_to_vector(ours.policy.parameters()) - start
    assert moved.abs().max() > 1e-3  # 640 Adam steps at 3e-4 moved the policy
    _assert_same_parameters(ours, ref, rtol=1e-4, atol=2e-6)
    assert torch.equal(ours.generator.get_state(), ref.generator.get_state())


def test_update_goes_on_from_a_torch_adam_checkpoint() -> None:
    """PPO state saved by the autograd version (torch.optim.Adam moments) resumes here."""
    cfg = PPOConfig(lr=3e-4, epochs=2, minibatch=64)
    ours, ref = _both((11, 3, (64, 64)), cfg)
    ref.update(_batch(ref.policy, 512, 20))
    ours.policy.load_state_dict(ref.policy.state_dict())
    ours.value_fn.load_state_dict(ref.value_fn.state_dict())
    old_format = {
        "algorithm": "ppo",
        "policy_optim": ref.policy_optim.state_dict(),
        "critic_optim": ref.critic_optim.state_dict(),
        "generator": ref.generator.get_state(),
    }
    ours.load_state_dict(_saved(old_format))
    batch = _batch(ref.policy, 512, 21)
    ours.update(batch)
    ref.update(batch)
    _assert_same_parameters(ours, ref, rtol=1e-4, atol=1e-6)
    steps = [s["step"].item() for s in ours.policy_optim.state_dict()["state"].values()]
    assert steps == [32.0] * len(steps)  # 2 updates x 2 epochs x 8 minibatches


def test_ppo_learns_on_a_short_hopper_run() -> None:
    """The hand-derived steps train: 10 iterations of 2,000 steps raise the return 3 x."""
    assert_learns(learning_config("none", optimizer="ppo"))
