"""Policy optimizers of the RL core: TRPO (the paper's optimizer) and PPO.

Both take a `PolicyBatch` of one collection, update a `GaussianMLPPolicy` in
place, fit its `ValueMLP` critic to the returns, and report `UpdateStats`.
Their only randomness (the Fisher subsample, minibatch shuffles) comes from
their own `torch.Generator`, which `state_dict()` holds with the Adam states,
so a resumed run repeats an uninterrupted one bit for bit on CPU.

TRPO's Fisher-vector product is analytic for the Gaussian policy
(`GaussianFisher`): F v = J^T M J v / n, with M = diag(1/sigma^2) on the mean
and 2 on each log-std, the layer activations cached once per update. Flat
parameter vectors follow `policy.parameters()` order: log_std comes first.

`TRPOConfig()` is this project's TRPO, stronger than rllab's (CG damping 0.1,
the Fisher on a 20 % subsample, an MLP critic); `trpo_config(config)` gives
rllab's settings for `trpo_preset="rllab"` (damping 1e-5, the whole batch),
where the critic is rllab's `LinearFeatureBaseline`, which the trainer fits
when it builds the batch (as rllab's sampler does): TRPO then fits nothing
and reports the baseline's last fit. docs/rl-core.md lists the deviations.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn
from torch.nn.utils import parameters_to_vector

from worker.rl.config import ConfigError, TrainConfig
from worker.rl.networks import (
    Critic,
    GaussianMLPPolicy,
    LinearFeatureBaseline,
    ValueMLP,
    gaussian_kl,
    gaussian_log_prob,
)
from worker.rl.ppo_kernels import ClippedSurrogateGrad, FusedAdam, ValueLossGrad, clip_grad_norm

FVP = Callable[[Tensor], Tensor]


class PolicyBatch(NamedTuple):
    """One collection's samples, flattened over time and environments."""

    obs: Tensor
    """(N, obs_dim) float32, already normalized."""
    actions: Tensor
    """(N, act_dim) float32, the raw (unclipped) Gaussian samples."""
    advantages: Tensor
    """(N,) float32, raw GAE (the optimizer normalizes them)."""
    returns: Tensor
    """(N,) float32, the critic's targets."""


@dataclass
class UpdateStats:
    """What one update did."""

    kl: float
    """Mean KL(old || new) over the batch after the step."""
    entropy: float
    """Entropy of the new action distribution."""
    policy_loss: float
    """-surrogate at the old parameters (about 0: normalized advantages, ratio 1)."""
    surrogate_gain: float
    """Surrogate (PPO: clipped objective) after the step minus before."""
    value_loss: float
    """Critic MSE to the returns on the batch after the fit."""
    value_loss_before: float
    """Critic MSE before the fit."""
    backtracks: int
    """TRPO: line-search shrinks before acceptance (max_backtracks: none accepted,
    parameters kept). PPO: -1."""

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


class _OldPolicy(NamedTuple):
    mean: Tensor
    log_std: Tensor
    logp: Tensor


# ---------------------------------------------------------------- helpers


def normalize_advantages(adv: Tensor, eps: float = 1e-8) -> Tensor:
    """(adv - mean) / (std + eps), population std (a single sample gives 0)."""
    return (adv - adv.mean()) / (adv.std(correction=0) + eps)


def _cast_batch(batch: PolicyBatch, dtype: torch.dtype) -> PolicyBatch:
    obs, actions, adv, ret = (t.detach().to(dtype) for t in batch)
    return PolicyBatch(obs, actions, adv.reshape(-1), ret.reshape(-1))


def _dtype(module: nn.Module) -> torch.dtype:
    return next(module.parameters()).dtype


def _flat(tensors: Iterable[Tensor]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def _assign_flat(params: list[nn.Parameter], vec: Tensor) -> None:
    """In-place inverse of parameters_to_vector (same order, storages kept)."""
    with torch.no_grad():
        for p, chunk in zip(params, vec.split([p.numel() for p in params]), strict=True):
            p.copy_(chunk.view_as(p))


def _snapshot(policy: GaussianMLPPolicy, batch: PolicyBatch) -> _OldPolicy:
    with torch.no_grad():
        mean = policy.mean(batch.obs)
        log_std = policy.log_std.detach().clone()
        return _OldPolicy(mean, log_std, gaussian_log_prob(mean, log_std, batch.actions))


def _mean_kl(policy: GaussianMLPPolicy, obs: Tensor, old: _OldPolicy) -> float:
    with torch.no_grad():
        return gaussian_kl(old.mean, old.log_std, policy.mean(obs), policy.log_std).mean().item()


def _value_mse(value_fn: ValueMLP, obs: Tensor, returns: Tensor) -> float:
    with torch.no_grad():
        return (value_fn(obs) - returns).pow(2).mean().item()


def fit_value_fn(
    value_fn: Critic,
    optim: torch.optim.Optimizer | None,
    batch: PolicyBatch,
    epochs: int,
    minibatch: int,
    generator: torch.Generator,
) -> tuple[float, float]:
    """Adam epochs of MSE to the returns on shuffled minibatches: (mse before, after).

    A `LinearFeatureBaseline` was fit by ridge when its batch was built (its features need
    the steps' episode ages, `batches.fit_baseline`): its last fit is returned.
    """
    if isinstance(value_fn, LinearFeatureBaseline):
        return value_fn.last_fit
    assert optim is not None, "an MLP critic needs its optimizer"
    dtype = _dtype(value_fn)
    obs, returns = batch.obs.to(dtype), batch.returns.to(dtype)
    before = _value_mse(value_fn, obs, returns)
    for _ in range(epochs):
        for idx in torch.randperm(obs.shape[0], generator=generator).split(minibatch):
            loss = (value_fn(obs[idx]) - returns[idx]).pow(2).mean()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
    optim.zero_grad(set_to_none=True)
    return before, _value_mse(value_fn, obs, returns)


def _adam(module: nn.Module, lr: float) -> torch.optim.Adam:
    """Adam, fused (one kernel for all parameters: about 10 % off a critic fit on CPU)."""
    return torch.optim.Adam(module.parameters(), lr=lr, fused=True)


def _linear(layer: nn.Module) -> nn.Linear:
    if not isinstance(layer, nn.Linear):
        raise TypeError(f"policy layers must be nn.Linear, got {type(layer).__name__}")
    return layer


def _check_algorithm(state: dict[str, Any], name: str) -> None:
    if state.get("algorithm") != name:
        raise ValueError(f"state is for {state.get('algorithm')!r}, not {name!r}")


# ---------------------------------------------------------------- Fisher


class GaussianFisher:
    """Analytic F v for the mean KL of a GaussianMLPPolicy at its current parameters.

    J is the Jacobian of the mean over the MLP's parameters: J v by a
    forward-mode pass through the tanh layers, J^T u by a manual backward,
    both on activations cached here once. The log-std block is 2 I. Returns
    F v + damping v, flat in `policy.parameters()` order.
    """

    def __init__(self, policy: GaussianMLPPolicy, obs: Tensor, damping: float) -> None:
        named = list(policy.named_parameters())
        self.names = [n for n, _ in named]
        self.shapes = [p.shape for _, p in named]
        self.sizes = [p.numel() for _, p in named]
        n_layers = len(policy.layers)
        expected = {"log_std"} | {
            f"layers.{i}.{k}" for i in range(n_layers) for k in ("weight", "bias")
        }
        if set(self.names) != expected:
            raise ValueError(f"unexpected policy parameters {self.names}")
        with torch.no_grad():
            _, self.inputs = policy.mean_with_activations(obs)
            self.dtanh = [1.0 - h * h for h in self.inputs[1:]]
            self.weights = [_linear(layer).weight.detach() for layer in policy.layers]
            self.mean_scale = torch.exp(-2.0 * policy.log_std.detach()) / obs.shape[0]
        self.damping = damping

    def __call__(self, v: Tensor) -> Tensor:
        parts = dict(zip(self.names, v.split(self.sizes), strict=True))
        parts = {n: parts[n].view(s) for n, s in zip(self.names, self.shapes, strict=True)}
        out = self._vjp(self._jvp(parts) * self.mean_scale)
        out["log_std"] = 2.0 * parts["log_std"]
        return _flat(out[n] for n in self.names) + self.damping * v

    def _jvp(self, parts: dict[str, Tensor]) -> Tensor:
        """J v: the tangent of the mean, (n, act_dim)."""
        tangent: Tensor | None = None
        for i, (x, w) in enumerate(zip(self.inputs, self.weights, strict=True)):
            dz = torch.addmm(parts[f"layers.{i}.bias"], x, parts[f"layers.{i}.weight"].t())
            if tangent is not None:
                dz = dz.addmm_(tangent, w.t())
            if i < len(self.dtanh):
                tangent = dz * self.dtanh[i]
        return dz

    def _vjp(self, u: Tensor) -> dict[str, Tensor]:
        """J^T u, by parameter name (the mean part only)."""
        out: dict[str, Tensor] = {}
        for i in range(len(self.weights) - 1, -1, -1):
            out[f"layers.{i}.weight"] = u.t() @ self.inputs[i]
            out[f"layers.{i}.bias"] = u.sum(0)
            if i > 0:
                u = (u @ self.weights[i]) * self.dtanh[i - 1]
        return out


def fisher_vector_product_autograd(
    policy: GaussianMLPPolicy, obs: Tensor, v: Tensor, damping: float
) -> Tensor:
    """Reference F v + damping v by double backprop of the mean KL (tests only: slow)."""
    params = list(policy.parameters())
    mean, log_std = policy.mean(obs), policy.log_std
    kl = gaussian_kl(mean.detach(), log_std.detach(), mean, log_std).mean()
    grads = torch.autograd.grad(kl, params, create_graph=True)
    hv = torch.autograd.grad((_flat(grads) * v).sum(), params)
    return _flat(hv) + damping * v


def conjugate_gradient(fvp: FVP, b: Tensor, iters: int, tol: float = 1e-10) -> Tensor:
    """Approximately solve F x = b (F symmetric positive definite)."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr.item() < tol:
            break
        fp = fvp(p)
        alpha = rr / (p @ fp)
        x.add_(alpha * p)
        r.sub_(alpha * fp)
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


# ---------------------------------------------------------------- TRPO


@dataclass
class TRPOConfig:
    """This project's TRPO (stronger than rllab's: docs/rl-core.md, deviations); the critic
    fitted by Adam. `RLLAB_TRPO` holds rllab's settings."""

    max_kl: float = 0.01
    """Trust region: the accepted step's mean KL(old || new) is at most this."""
    cg_iters: int = 10
    """Conjugate-gradient iterations for F x = g."""
    cg_damping: float = 0.1
    """Added to the Fisher's diagonal (F + damping I)."""
    backtrack_ratio: float = 0.8
    """Line search: each try shrinks the step by this factor."""
    max_backtracks: int = 15
    """Line search: tries (step * ratio^0 .. ratio^(max_backtracks - 1))."""
    fisher_subsample: float = 0.2
    """Fraction of the batch (at least min(N, 256) samples) for Fisher-vector products."""
    vf_lr: float = 5e-3
    """Critic Adam learning rate."""
    vf_epochs: int = 6
    """Critic epochs over the batch per update."""
    vf_minibatch: int = 512
    """Critic minibatch size."""


class TRPO:
    """Trust region policy optimization (Schulman et al. 2015), natural gradient + line search."""

    algorithm = "trpo"

    def __init__(
        self, policy: GaussianMLPPolicy, value_fn: Critic, cfg: TRPOConfig, seed: int
    ) -> None:
        self.policy, self.value_fn, self.cfg = policy, value_fn, cfg
        self.generator = torch.Generator().manual_seed(seed)
        self.critic_optim = (
            None if isinstance(value_fn, LinearFeatureBaseline) else _adam(value_fn, cfg.vf_lr)
        )

    def update(self, batch: PolicyBatch) -> UpdateStats:
        batch = _cast_batch(batch, _dtype(self.policy))
        surr_old, kl, gain, backtracks = self._policy_step(batch)
        v_before, v_after = self._fit_critic(batch)
        return UpdateStats(
            kl=kl,
            entropy=self.policy.entropy().item(),
            policy_loss=-surr_old,
            surrogate_gain=gain,
            value_loss=v_after,
            value_loss_before=v_before,
            backtracks=backtracks,
        )

    def _fit_critic(self, batch: PolicyBatch) -> tuple[float, float]:
        cfg = self.cfg
        return fit_value_fn(
            self.value_fn, self.critic_optim, batch, cfg.vf_epochs, cfg.vf_minibatch, self.generator
        )

    def _policy_step(self, batch: PolicyBatch) -> tuple[float, float, float, int]:
        """Natural-gradient step with line search: (surrogate before, kl, gain, backtracks)."""
        policy = self.policy
        adv = normalize_advantages(batch.advantages)
        mean = policy.mean(batch.obs)
        logp = gaussian_log_prob(mean, policy.log_std, batch.actions)
        old = _OldPolicy(mean.detach(), policy.log_std.detach().clone(), logp.detach())
        surr = (torch.exp(logp - old.logp) * adv).mean()
        g = _flat(torch.autograd.grad(surr, list(policy.parameters())))
        step = self._natural_step(batch.obs, g)
        if step is None:
            return surr.item(), 0.0, 0.0, self.cfg.max_backtracks
        return (surr.item(), *self._line_search(batch, adv, old, step, surr.item()))

    def _natural_step(self, obs: Tensor, g: Tensor) -> Tensor | None:
        """x = F^-1 g by CG, scaled to the trust region edge; None when degenerate."""
        fvp = self._fisher(self._fisher_obs(obs))
        x = conjugate_gradient(fvp, g, self.cfg.cg_iters)
        xfx = (x @ fvp(x)).item()
        if not math.isfinite(xfx) or xfx <= 0.0:
            return None
        return x * math.sqrt(2.0 * self.cfg.max_kl / xfx)

    def _fisher_obs(self, obs: Tensor) -> Tensor:
        n = obs.shape[0]
        k = min(n, max(256, math.ceil(self.cfg.fisher_subsample * n)))
        if k >= n:
            return obs
        return obs[torch.randperm(n, generator=self.generator)[:k]]

    def _fisher(self, obs: Tensor) -> FVP:
        return GaussianFisher(self.policy, obs, self.cfg.cg_damping)

    def _line_search(
        self, batch: PolicyBatch, adv: Tensor, old: _OldPolicy, step: Tensor, surr_old: float
    ) -> tuple[float, float, int]:
        """First shrink with KL <= max_kl and a surrogate gain > 0: (kl, gain, backtracks)."""
        params = list(self.policy.parameters())
        theta_old = parameters_to_vector(params).detach().clone()
        cfg = self.cfg
        for k in range(cfg.max_backtracks):
            _assign_flat(params, theta_old + cfg.backtrack_ratio**k * step)
            kl, surr = self._evaluate(batch, adv, old)
            if math.isfinite(kl) and math.isfinite(surr) and kl <= cfg.max_kl and surr > surr_old:
                return kl, surr - surr_old, k
        _assign_flat(params, theta_old)
        return 0.0, 0.0, cfg.max_backtracks

    def _evaluate(self, batch: PolicyBatch, adv: Tensor, old: _OldPolicy) -> tuple[float, float]:
        with torch.no_grad():
            mean, log_std = self.policy.mean(batch.obs), self.policy.log_std
            kl = gaussian_kl(old.mean, old.log_std, mean, log_std).mean()
            logp = gaussian_log_prob(mean, log_std, batch.actions)
            return kl.item(), (torch.exp(logp - old.logp) * adv).mean().item()

    def state_dict(self) -> dict[str, Any]:
        return {
            "algorithm": self.algorithm,
            "critic_optim": None if self.critic_optim is None else self.critic_optim.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_algorithm(state, self.algorithm)
        if (state["critic_optim"] is None) != (self.critic_optim is None):
            raise ValueError("state and optimizer disagree on the critic (MLP or linear)")
        if self.critic_optim is not None:
            self.critic_optim.load_state_dict(state["critic_optim"])
        self.generator.set_state(state["generator"])


RLLAB_TRPO = TRPOConfig(cg_damping=1e-5, fisher_subsample=1.0)
"""rllab's `ConjugateGradientOptimizer` as its TRPO uses it: reg_coeff 1e-5 on the Hessian
of the KL, no subsample (subsample_factor 1), 10 CG iterations, backtracking ratio 0.8 over
15 tries. The vf_* fields go unused: rllab's critic is the linear baseline."""


def trpo_config(config: TrainConfig) -> TRPOConfig:
    """The run's TRPO settings: this project's by default, rllab's for trpo_preset rllab."""
    base = RLLAB_TRPO if config.rllab else TRPOConfig()
    return replace(base, max_kl=config.max_kl)


# ---------------------------------------------------------------- PPO


@dataclass
class PPOConfig:
    """PPO-clip; the critic is separate (its own Adam, same epochs and minibatch)."""

    clip: float = 0.2
    """Probability-ratio clip range epsilon."""
    epochs: int = 10
    """Epochs over the batch per update (policy, then critic)."""
    minibatch: int = 64
    """Minibatch size (policy and critic)."""
    lr: float = 1e-4
    """Policy Adam learning rate (log_std included)."""
    vf_lr: float = 1e-3
    """Critic Adam learning rate."""
    max_grad_norm: float = 0.5
    """Clip of the policy gradient's global norm."""
    target_kl: float | None = None
    """Stop the policy epochs early once the full-batch mean KL exceeds this."""


class PPO:
    """Proximal policy optimization (Schulman et al. 2017), clipped surrogate.

    Advantages are normalized once over the whole batch (not per minibatch). The
    minibatch steps use hand-derived gradients and torch's fused Adam kernel
    (`worker/rl/ppo_kernels.py`), autograd's math without its graph: the policy's
    epochs first, then the critic's, each epoch on a fresh permutation from the
    optimizer's generator.
    """

    algorithm = "ppo"

    def __init__(
        self, policy: GaussianMLPPolicy, value_fn: ValueMLP, cfg: PPOConfig, seed: int
    ) -> None:
        self.policy, self.value_fn, self.cfg = policy, value_fn, cfg
        self.generator = torch.Generator().manual_seed(seed)
        self.policy_optim = FusedAdam(list(policy.parameters()), cfg.lr)
        self.critic_optim = FusedAdam(list(value_fn.parameters()), cfg.vf_lr)

    def update(self, batch: PolicyBatch) -> UpdateStats:
        batch = _cast_batch(batch, _dtype(self.policy))
        adv = normalize_advantages(batch.advantages)
        old = _snapshot(self.policy, batch)
        with torch.no_grad():
            objective_before = self.clipped_objective(batch, adv, old).item()
            self._policy_epochs(batch, adv, old)
            objective_after = self.clipped_objective(batch, adv, old).item()
            v_before, v_after = self._fit_critic(batch)
        return UpdateStats(
            kl=_mean_kl(self.policy, batch.obs, old),
            entropy=self.policy.entropy().item(),
            policy_loss=-objective_before,
            surrogate_gain=objective_after - objective_before,
            value_loss=v_after,
            value_loss_before=v_before,
            backtracks=-1,
        )

    def clipped_objective(
        self, batch: PolicyBatch, adv: Tensor, old: _OldPolicy, idx: Tensor | None = None
    ) -> Tensor:
        """mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A)) on rows idx (all if None)."""
        obs, actions, logp_old = batch.obs, batch.actions, old.logp
        if idx is not None:
            obs, actions, logp_old, adv = obs[idx], actions[idx], logp_old[idx], adv[idx]
        ratio = torch.exp(self.policy.log_prob(obs, actions) - logp_old)
        clipped = ratio.clamp(1.0 - self.cfg.clip, 1.0 + self.cfg.clip)
        return torch.minimum(ratio * adv, clipped * adv).mean()

    def _policy_epochs(self, batch: PolicyBatch, adv: Tensor, old: _OldPolicy) -> None:
        """Adam steps on -L^CLIP, the gradient's global norm clipped at max_grad_norm."""
        cfg = self.cfg
        grad = ClippedSurrogateGrad(self.policy, cfg.clip)
        rows = (batch.obs, batch.actions, adv, old.logp)
        for _ in range(cfg.epochs):
            for obs, actions, a, logp_old in _minibatches(rows, cfg.minibatch, self.generator):
                grads = grad(obs, actions, a, logp_old)
                clip_grad_norm(grad.flat, cfg.max_grad_norm)
                self.policy_optim.step(grads)
            if cfg.target_kl is not None and _mean_kl(self.policy, batch.obs, old) > cfg.target_kl:
                break

    def _fit_critic(self, batch: PolicyBatch) -> tuple[float, float]:
        """`fit_value_fn`'s Adam epochs of MSE to the returns: (mse before, after)."""
        dtype = _dtype(self.value_fn)
        obs, returns = batch.obs.to(dtype), batch.returns.to(dtype)
        before = _value_mse(self.value_fn, obs, returns)
        grad = ValueLossGrad(self.value_fn)
        for _ in range(self.cfg.epochs):
            for o, r in _minibatches((obs, returns), self.cfg.minibatch, self.generator):
                self.critic_optim.step(grad(o, r))
        return before, _value_mse(self.value_fn, obs, returns)

    def state_dict(self) -> dict[str, Any]:
        return {
            "algorithm": self.algorithm,
            "policy_optim": self.policy_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_algorithm(state, self.algorithm)
        self.policy_optim.load_state_dict(state["policy_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.generator.set_state(state["generator"])


def _minibatches(
    tensors: tuple[Tensor, ...], minibatch: int, generator: torch.Generator
) -> Iterator[tuple[Tensor, ...]]:
    """One epoch: the rows in a fresh random order (`torch.randperm`), in minibatches.

    The same rows as indexing with each of `randperm(n).split(minibatch)`, gathered
    once per epoch instead of once per minibatch."""
    perm = torch.randperm(tensors[0].shape[0], generator=generator)
    shuffled = [t[perm] for t in tensors]
    for start in range(0, len(perm), minibatch):
        yield tuple(t[start : start + minibatch] for t in shuffled)


def make_optimizer(
    name: str, policy: GaussianMLPPolicy, value_fn: Critic, config: TrainConfig, seed: int
) -> TRPO | PPO:
    """The optimizer `name` ("trpo" or "ppo") with the run's settings (`trpo_config`)."""
    if name == "trpo":
        return TRPO(policy, value_fn, trpo_config(config), seed)
    if name == "ppo":
        cfg = PPOConfig(
            clip=config.ppo_clip,
            epochs=config.ppo_epochs,
            minibatch=config.ppo_minibatch,
            lr=config.ppo_lr,
        )
        if not isinstance(value_fn, ValueMLP):
            raise ConfigError("trpo_preset", "PPO fits an MLP critic, not a linear baseline")
        return PPO(policy, value_fn, cfg, seed)
    raise ConfigError("optimizer", f"one of ['trpo', 'ppo'], got {name!r}")
