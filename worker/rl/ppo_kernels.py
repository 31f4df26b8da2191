"""PPO's minibatch steps without autograd: hand-derived gradients and a fused Adam.

A PPO update at SB3's settings (2,048 samples, minibatch 64, 10 epochs) takes
640 minibatch steps on tensors of 64 rows, where autograd's graph, the
optimizer's bookkeeping and `clip_grad_norm_` cost more than the arithmetic.
Here each step is a few `addmm`/`mm` and elementwise ops under `no_grad`:

- `MLPGrad`: the tanh MLP of `networks.mlp_forward` (tanh after every layer
  but the last), its forward caching each layer's input, its backward writing
  dL/dW and dL/db into buffers kept across steps.
- `ClippedSurrogateGrad`: the gradient of -L^CLIP (Schulman et al. 2017, eq. 7)
  for a `GaussianMLPPolicy` with respect to log_std and every layer, in
  `policy.parameters()` order.
- `ValueLossGrad`: the gradient of the critic's MSE to the returns.
- `clip_grad_norm`: `torch.nn.utils.clip_grad_norm_`'s rescaling of the
  gradients' global 2-norm, on one flat buffer that holds them all.
- `FusedAdam`: `torch.optim.Adam(fused=True)`'s step (the same kernel,
  `torch._fused_adam_`) and its `state_dict` format, so checkpoints written
  with torch's Adam load here and the other way round. It does not build a
  `torch.optim.Optimizer`, whose first construction imports `torch._dynamo`
  (about 1.5 s of a short run's start).

The math is autograd's; `tests/unit/test_ppo_fast.py` compares every gradient
with autograd's and whole updates with the autograd reference update.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils import parameters_to_vector

from worker.rl.networks import LOG_2PI, GaussianMLPPolicy, ValueMLP


def _linear(layer: nn.Module) -> nn.Linear:
    if not isinstance(layer, nn.Linear):
        raise TypeError(f"MLP layers must be nn.Linear, got {type(layer).__name__}")
    return layer


def _views(params: list[Tensor], flat: Tensor | None) -> list[Tensor]:
    """Gradient buffers shaped as `params`, consecutive views of one flat tensor."""
    n = sum(p.numel() for p in params)
    if flat is None:
        flat = params[0].new_zeros(n)
    if flat.numel() != n:
        raise ValueError(f"flat gradient of {flat.numel()} elements for {n} parameters")
    chunks = flat.split([p.numel() for p in params])
    return [c.view_as(p) for c, p in zip(chunks, params, strict=True)]


class MLPGrad:
    """Forward and hand-derived backward of a tanh MLP, on its parameters in place."""

    def __init__(self, layers: nn.ModuleList, flat_grad: Tensor | None = None) -> None:
        """flat_grad: where the gradients live (views of it, in parameter order); a new
        buffer when None."""
        linears = [_linear(layer) for layer in layers]
        self.weights = [layer.weight.detach() for layer in linears]
        self.weights_t = [w.t() for w in self.weights]  # views: they follow in-place steps
        self.biases = [layer.bias.detach() for layer in linears]
        params = [p for pair in zip(self.weights, self.biases, strict=True) for p in pair]
        grads = _views(params, flat_grad)
        self.grad_weights, self.grad_biases = grads[0::2], grads[1::2]
        self.inputs: list[Tensor] = []

    def grads(self) -> list[Tensor]:
        """dL/dW_0, dL/db_0, dL/dW_1, ... (`nn.ModuleList.parameters()` order)."""
        return [g for pair in zip(self.grad_weights, self.grad_biases, strict=True) for g in pair]

    def forward(self, x: Tensor) -> Tensor:
        """The MLP's output; every layer's input (x, then each tanh output) kept for backward."""
        self.inputs = [x]
        last = len(self.weights) - 1
        for i, (w_t, b) in enumerate(zip(self.weights_t, self.biases, strict=True)):
            x = torch.addmm(b, x, w_t)
            if i < last:
                x = x.tanh_()
                self.inputs.append(x)
        return x

    def backward(self, d_out: Tensor) -> None:
        """dL/dparameters from dL/doutput of the last forward, into the grad buffers."""
        d = d_out
        for i in range(len(self.weights) - 1, -1, -1):
            torch.mm(d.t(), self.inputs[i], out=self.grad_weights[i])
            torch.sum(d, 0, out=self.grad_biases[i])
            if i > 0:
                h = self.inputs[i]
                d = torch.mm(d, self.weights[i])
                d.addcmul_(d, h * h, value=-1.0)  # d * tanh' = d * (1 - tanh^2)


class ClippedSurrogateGrad:
    """Gradient of -L^CLIP on a minibatch for a `GaussianMLPPolicy`.

    L^CLIP = mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), r = pi(a|s) / pi_old(a|s).
    dL/dr is A where the unclipped term is the minimum (or both are equal: r inside
    the clip range) and 0 where the clipped term is, as autograd gives for
    `torch.minimum` and `clamp`. Through log pi = -sum(z^2 / 2 + log_std + log(2 pi) / 2),
    z = (a - mu) / sigma: dlog pi/dmu = z / sigma and dlog pi/dlog_std = z^2 - 1.
    """

    def __init__(self, policy: GaussianMLPPolicy, clip: float) -> None:
        self.log_std = policy.log_std.detach()
        self.flat = torch.zeros_like(parameters_to_vector(policy.parameters()).detach())
        """Every gradient, in `policy.parameters()` order (what `clip_grad_norm` scales)."""
        k = self.log_std.numel()
        self.grad_log_std = self.flat[:k]
        self.mlp = MLPGrad(policy.layers, self.flat[k:])
        self.clip = clip

    def grads(self) -> list[Tensor]:
        """The gradient buffers in `policy.parameters()` order (log_std first)."""
        return [self.grad_log_std, *self.mlp.grads()]

    def __call__(self, obs: Tensor, actions: Tensor, adv: Tensor, logp_old: Tensor) -> list[Tensor]:
        """Fills and returns `grads()` for the rows given."""
        n, act_dim = actions.shape
        inv_std = torch.exp(-self.log_std)
        z = (actions - self.mlp.forward(obs)).mul_(inv_std)
        z2 = z * z
        log_norm = self.log_std.sum() + 0.5 * LOG_2PI * act_dim
        ratio = z2.sum(-1).mul_(-0.5).sub_(log_norm).sub_(logp_old).exp_()
        ratio_adv = ratio * adv
        unclipped_is_min = ratio_adv <= ratio.clamp_(1.0 - self.clip, 1.0 + self.clip).mul_(adv)
        d_logp = ratio_adv.mul_(unclipped_is_min).mul_(-1.0 / n).unsqueeze_(-1)
        torch.sum(z2.sub_(1.0).mul_(d_logp), 0, out=self.grad_log_std)
        self.mlp.backward(z.mul_(inv_std).mul_(d_logp))
        return self.grads()


class ValueLossGrad:
    """Gradient of the critic's loss mean((V(s) - R)^2) on a minibatch."""

    def __init__(self, value_fn: ValueMLP) -> None:
        self.mlp = MLPGrad(value_fn.layers)

    def grads(self) -> list[Tensor]:
        return self.mlp.grads()

    def __call__(self, obs: Tensor, returns: Tensor) -> list[Tensor]:
        """Fills and returns `grads()` for the rows given."""
        error = self.mlp.forward(obs).squeeze(-1) - returns
        self.mlp.backward(error.mul_(2.0 / obs.shape[0]).unsqueeze(-1))
        return self.grads()


def clip_grad_norm(flat_grad: Tensor, max_norm: float) -> None:
    """Scale the gradient in place so that its 2-norm is at most max_norm, as
    `torch.nn.utils.clip_grad_norm_` does (factor max_norm / (norm + 1e-6), at most 1),
    on all gradients at once (`ClippedSurrogateGrad.flat`)."""
    total = torch.linalg.vector_norm(flat_grad)
    flat_grad.mul_((max_norm / (total + 1e-6)).clamp_(max=1.0))


class FusedAdam:
    """`torch.optim.Adam(params, lr, fused=True)` stepped on given gradients.

    The state (step, exp_avg, exp_avg_sq per parameter, created at the first step) and
    `state_dict()` are torch's, so either loads the other's.
    """

    def __init__(
        self,
        params: list[nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params: list[Tensor] = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.steps: list[Tensor] = []
        self.exp_avgs: list[Tensor] = []
        self.exp_avg_sqs: list[Tensor] = []

    def step(self, grads: list[Tensor]) -> None:
        """One Adam step of the parameters (in place, as torch.optim does: under no_grad)."""
        if not self.steps:
            self._init_state()
        with torch.no_grad():
            torch._foreach_add_(self.steps, 1)
            torch._fused_adam_(
                self.params,
                grads,
                self.exp_avgs,
                self.exp_avg_sqs,
                [],
                self.steps,
                amsgrad=False,
                lr=self.lr,
                beta1=self.betas[0],
                beta2=self.betas[1],
                weight_decay=0.0,
                eps=self.eps,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )

    def _init_state(self) -> None:
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in self.params]
        self.exp_avgs = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p) for p in self.params]

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam's format (one parameter group, parameters numbered 0..n-1)."""
        state = {
            i: {"step": s.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
            for i, (s, m, v) in enumerate(
                zip(self.steps, self.exp_avgs, self.exp_avg_sqs, strict=True)
            )
        }
        group = {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "weight_decay": 0,
            "amsgrad": False,
            "maximize": False,
            "foreach": None,
            "capturable": False,
            "differentiable": False,
            "fused": True,
            "decoupled_weight_decay": False,
            "params": list(range(len(self.params))),
        }
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Loads this class's or torch.optim.Adam's state (torch's loading casts alike)."""
        (group,) = state_dict["param_groups"]
        if len(group["params"]) != len(self.params):
            raise ValueError("state and optimizer have different numbers of parameters")
        if group.get("amsgrad") or group.get("weight_decay") or group.get("maximize"):
            raise ValueError("only plain Adam states load (no amsgrad, weight decay, maximize)")
        self.lr, self.betas, self.eps = float(group["lr"]), tuple(group["betas"]), group["eps"]
        states = [state_dict["state"].get(k) for k in group["params"]]
        if all(s is None for s in states):
            self.steps, self.exp_avgs, self.exp_avg_sqs = [], [], []
            return
        if any(s is None for s in states):
            raise ValueError("state holds moments for only some parameters")
        self.steps = [torch.as_tensor(s["step"]).to(torch.float32).clone() for s in states]
        pairs = list(zip(states, self.params, strict=True))
        self.exp_avgs = [s["exp_avg"].to(p.dtype).clone() for s, p in pairs]
        self.exp_avg_sqs = [s["exp_avg_sq"].to(p.dtype).clone() for s, p in pairs]
