"""Policies, value functions (an MLP critic, rllab's linear feature baseline) and the
running observation normalizer.

Every policy in a run (the agent and each adversary of the herd) is a
`GaussianMLPPolicy`: a tanh MLP giving the mean of a diagonal Gaussian with a
state-independent log standard deviation, as in rllab's `GaussianMLPPolicy`.
The rollout engine evaluates these policies itself from their weights
(`mlp_weights`), so the layout here is the contract: `layers[i]` are
`nn.Linear`, tanh after every hidden layer, none after the last.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

LOG_2PI = math.log(2.0 * math.pi)


def _mlp_layers(sizes: Sequence[int], last_gain: float) -> nn.ModuleList:
    layers = nn.ModuleList()
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layer = nn.Linear(n_in, n_out)
        gain = last_gain if i == len(sizes) - 2 else math.sqrt(2.0)
        nn.init.orthogonal_(layer.weight, gain=gain)
        nn.init.zeros_(layer.bias)
        layers.append(layer)
    return layers


def mlp_forward(layers: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
    """tanh MLP: tanh after every layer but the last."""
    for layer in layers[:-1]:
        x = torch.tanh(layer(x))
    return layers[-1](x)


class GaussianMLPPolicy(nn.Module):
    """pi(a|s) = N(mu(s), diag(exp(log_std))^2), mu a tanh MLP."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int] = (256, 256, 256),
        init_log_std: float = 0.0,
    ) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.hidden_sizes = tuple(hidden_sizes)
        # Own parameters come before submodules' in parameters(): log_std is
        # the first entry of a flat parameter vector.
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.layers = _mlp_layers([obs_dim, *hidden_sizes, act_dim], last_gain=0.01)

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return mlp_forward(self.layers, obs)

    def mean_with_activations(self, obs: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The mean and every layer's input (obs, then each tanh output)."""
        inputs = [obs]
        x = obs
        for layer in self.layers[:-1]:
            x = torch.tanh(layer(x))
            inputs.append(x)
        return self.layers[-1](x), inputs

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(self.mean(obs), self.log_std, actions)

    def entropy(self) -> torch.Tensor:
        """Entropy of the action distribution (the same for every state)."""
        return (self.log_std + 0.5 * (1.0 + LOG_2PI)).sum()

    def mlp_weights(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W^T, b) per layer as float32 numpy, W^T of shape (in, out)."""
        out = []
        for layer in self.layers:
            assert isinstance(layer, nn.Linear)
            W = layer.weight.detach().t().contiguous().numpy().astype(np.float32)
            out.append((W, layer.bias.detach().numpy().astype(np.float32)))
        return out


def gaussian_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor
) -> torch.Tensor:
    """Log density of a diagonal Gaussian, summed over action dimensions."""
    z = (actions - mean) * torch.exp(-log_std)
    return -(0.5 * z.pow(2) + log_std + 0.5 * LOG_2PI).sum(-1)


def gaussian_kl(
    mean_old: torch.Tensor,
    log_std_old: torch.Tensor,
    mean_new: torch.Tensor,
    log_std_new: torch.Tensor,
) -> torch.Tensor:
    """KL(old || new) per state, summed over action dimensions."""
    var_old = torch.exp(2.0 * log_std_old)
    var_new = torch.exp(2.0 * log_std_new)
    kl = log_std_new - log_std_old + (var_old + (mean_old - mean_new).pow(2)) / (2.0 * var_new)
    return (kl - 0.5).sum(-1)


class ValueMLP(nn.Module):
    """V(s): a tanh MLP with a scalar output."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int] = (256, 256, 256)) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.hidden_sizes = tuple(hidden_sizes)
        self.layers = _mlp_layers([obs_dim, *hidden_sizes, 1], last_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return mlp_forward(self.layers, obs).squeeze(-1)


def ridge_fit(
    features: np.ndarray, targets: np.ndarray, reg_coeff: float, tries: int = 5
) -> tuple[np.ndarray | None, float]:
    """Ridge regression as rllab's `LinearFeatureBaseline.fit`: (coefficients, reg_coeff used).

    Solves (X^T X + reg I) c = X^T y in float64, with reg multiplied by 10 after each
    solve that is not finite, `tries` solves in all (rllab: 5). rllab calls `lstsq` on
    that system; `solve` is used here so that a system singular in float64 (the ridge
    lost in rounding next to large X^T X entries) counts as not finite instead of
    getting a minimum-norm answer. (None, last reg) when every try failed.
    """
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64).reshape(-1)
    gram, rhs = x.T @ x, x.T @ y
    eye = np.identity(x.shape[1])
    reg = float(reg_coeff)
    for i in range(tries):
        if i:
            reg *= 10.0
        try:
            coeffs = np.linalg.solve(gram + reg * eye, rhs)
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(coeffs)):
            return coeffs, reg
    return None, reg


class LinearFeatureBaseline(nn.Module):
    """rllab's `LinearFeatureBaseline`: V(s, t) linear in hand-made features, fit by ridge.

    Features of a step at episode age t (steps since its episode's reset): the
    observation clipped to [-10, 10], its square, t/100, (t/100)^2, (t/100)^3 and 1
    (rllab's `_features`, with its path index as t). `fit` regresses them on the
    empirical discounted returns (`ridge_fit`, reg_coeff 1e-5); before the first fit
    every prediction is 0 (rllab's `predict` with no coefficients). The coefficients
    are a float64 buffer, so they travel in `state_dict()` and checkpoints. It has
    no parameters: nothing but `fit` changes it.
    """

    OBS_CLIP = 10.0
    TIME_SCALE = 100.0

    coeffs: torch.Tensor

    def __init__(self, obs_dim: int, reg_coeff: float = 1e-5) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.reg_coeff = reg_coeff
        self.register_buffer("coeffs", torch.zeros(2 * obs_dim + 4, dtype=torch.float64))
        self.last_reg_coeff: float | None = None
        """The ridge of the last successful fit (None: none yet)."""
        self.last_fit: tuple[float, float] = (math.nan, math.nan)
        """MSE to the targets before and after the last fit."""

    def features(self, obs: np.ndarray | torch.Tensor, ages: np.ndarray) -> np.ndarray:
        """(N, 2 obs_dim + 4) float64 features of N steps."""
        o = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        o = np.clip(o, -self.OBS_CLIP, self.OBS_CLIP)
        t = np.asarray(ages, dtype=np.float64).reshape(-1, 1) / self.TIME_SCALE
        return np.concatenate([o, o * o, t, t * t, t * t * t, np.ones_like(t)], axis=1)

    def predict(self, obs: np.ndarray | torch.Tensor, ages: np.ndarray) -> np.ndarray:
        """(N,) float64 values."""
        return self.features(obs, ages) @ self.coeffs.numpy()

    def fit(
        self, obs: np.ndarray | torch.Tensor, ages: np.ndarray, returns: np.ndarray | torch.Tensor
    ) -> tuple[float, float]:
        """Ridge fit to `returns`: (MSE before, after). Keeps the old coefficients when every
        solve fails (rllab would keep NaNs)."""
        x = self.features(obs, ages)
        y = np.asarray(returns, dtype=np.float64).reshape(-1)
        before = float(np.mean((x @ self.coeffs.numpy() - y) ** 2))
        coeffs, reg = ridge_fit(x, y, self.reg_coeff)
        if coeffs is not None:
            self.coeffs.copy_(torch.from_numpy(coeffs))
            self.last_reg_coeff = reg
        after = float(np.mean((x @ self.coeffs.numpy() - y) ** 2))
        self.last_fit = (before, after)
        return self.last_fit


Critic = ValueMLP | LinearFeatureBaseline
"""A policy's value function: the MLP critic (fit by Adam in the optimizer) or rllab's
linear feature baseline (fit by ridge when its batch is built, as rllab's sampler does)."""


class RunningNormalizer:
    """Running mean and variance of observations (parallel-merge update).

    Policies see `normalize(obs)`; the statistics are frozen during a
    collection and updated from its raw observations afterwards. Never updated
    and with `clip=math.inf` (`identity`), it passes observations through
    unchanged (mean 0, 1/sqrt(1 + eps) rounds to 1 in float32).
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.mean = np.zeros(dim, dtype=np.float64)
        self.var = np.ones(dim, dtype=np.float64)
        self.count = 0.0
        self.clip = clip
        self.eps = eps

    @classmethod
    def identity(cls, dim: int) -> RunningNormalizer:
        """Raw observations for the policies (rllab's, which normalize nothing)."""
        return cls(dim, clip=math.inf)

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, dtype=np.float64).reshape(-1, self.mean.size)
        if batch.shape[0] == 0:
            return
        b_mean, b_var, b_count = batch.mean(0), batch.var(0), float(batch.shape[0])
        total = self.count + b_count
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.mean = self.mean + delta * b_count / total
        self.var = m2 / total
        self.count = total

    def scale(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, 1/std) as float32, what the rollout engine applies."""
        inv_std = 1.0 / np.sqrt(self.var + self.eps)
        return self.mean.astype(np.float32), inv_std.astype(np.float32)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        mean, inv_std = self.scale()
        return np.clip((obs - mean) * inv_std, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "mean": torch.from_numpy(self.mean.copy()),
            "var": torch.from_numpy(self.var.copy()),
            "count": torch.tensor(self.count, dtype=torch.float64),
            "clip": torch.tensor(self.clip, dtype=torch.float64),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.mean = state["mean"].numpy().astype(np.float64).copy()
        self.var = state["var"].numpy().astype(np.float64).copy()
        self.count = float(state["count"])
        self.clip = float(state["clip"])
