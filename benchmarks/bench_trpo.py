"""Time one TRPO update (4,000 samples, 3 x 256 policy, obs 11, act 3) against a reference.

analytic:  `TRPO` as shipped: analytic Fisher-vector product on a 20 % subsample,
           critic Adam at minibatch 512, 6 epochs, lr 5e-3.
reference: the Fisher by double backprop of the mean KL on the full batch,
           critic Adam at minibatch 64, 5 epochs, lr 1e-3 (the earlier baseline).

Every timed update starts from the same networks and batch. Prints the fastest
and the median time of each (the fastest is the better estimate on a shared,
noisy machine), the ratio of the fastest, a policy-step / critic split
(fastest of each), and the KL reached.

    .venv/bin/python benchmarks/bench_trpo.py [--threads 1 2] [--repeats 5]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from worker.rl.networks import GaussianMLPPolicy, ValueMLP
from worker.rl.optim import (
    FVP,
    TRPO,
    PolicyBatch,
    TRPOConfig,
    UpdateStats,
    _cast_batch,
    fisher_vector_product_autograd,
    fit_value_fn,
)

OBS_DIM, ACT_DIM, HIDDEN = 11, 3, (256, 256, 256)


class ReferenceTRPO(TRPO):
    """TRPO with the autograd (double-backprop) Fisher-vector product."""

    def _fisher(self, obs: torch.Tensor) -> FVP:
        damping = self.cfg.cg_damping
        return lambda v: fisher_vector_product_autograd(self.policy, obs, v, damping)


def make_problem(n: int) -> tuple[GaussianMLPPolicy, ValueMLP, PolicyBatch]:
    torch.manual_seed(0)
    policy, value_fn = GaussianMLPPolicy(OBS_DIM, ACT_DIM, HIDDEN), ValueMLP(OBS_DIM, HIDDEN)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(n, OBS_DIM, generator=g)
    with torch.no_grad():
        mean = policy.mean(obs)
    noise = torch.exp(policy.log_std.detach()) * torch.randn(n, ACT_DIM, generator=g)
    adv = noise @ torch.tensor([2.0, -1.0, 0.5]) + torch.randn(n, generator=g)
    returns = 50.0 + 20.0 * torch.randn(n, generator=g)
    return policy, value_fn, PolicyBatch(obs, mean + noise, adv, returns)


def build(kind: str, policy: GaussianMLPPolicy, value_fn: ValueMLP) -> TRPO:
    policy, value_fn = copy.deepcopy(policy), copy.deepcopy(value_fn)
    if kind == "analytic":
        return TRPO(policy, value_fn, TRPOConfig(), seed=0)
    cfg = TRPOConfig(fisher_subsample=1.0, vf_lr=1e-3, vf_epochs=5, vf_minibatch=64)
    return ReferenceTRPO(policy, value_fn, cfg, seed=0)


def time_update(opt: TRPO, batch: PolicyBatch) -> tuple[float, UpdateStats]:
    start = time.perf_counter()
    stats = opt.update(batch)
    return time.perf_counter() - start, stats


def time_split(opt: TRPO, batch: PolicyBatch) -> tuple[float, float]:
    """(policy step, critic fit) seconds, the two halves of `update`."""
    batch = _cast_batch(batch, torch.float32)
    start = time.perf_counter()
    opt._policy_step(batch)
    mid = time.perf_counter()
    cfg = opt.cfg
    fit_value_fn(
        opt.value_fn, opt.critic_optim, batch, cfg.vf_epochs, cfg.vf_minibatch, opt.generator
    )
    return mid - start, time.perf_counter() - mid


def run(threads: int, repeats: int, n: int) -> None:
    torch.set_num_threads(threads)
    policy, value_fn, batch = make_problem(n)
    build("analytic", policy, value_fn).update(batch)  # warm-up
    fastest: dict[str, float] = {}
    for kind in ("analytic", "reference"):
        runs = [time_update(build(kind, policy, value_fn), batch) for _ in range(repeats)]
        fastest[kind] = min(t for t, _ in runs)
        median = statistics.median(t for t, _ in runs)
        stats = runs[0][1]
        split = [time_split(build(kind, policy, value_fn), batch) for _ in range(repeats)]
        step_s, critic_s = min(s for s, _ in split), min(c for _, c in split)
        print(
            f"threads={threads} {kind:9s} update {fastest[kind]:.3f} s (median {median:.3f}; "
            f"policy step {step_s:.3f} s, critic {critic_s:.3f} s) "
            f"kl {stats.kl:.5f} gain {stats.surrogate_gain:.4f} "
            f"backtracks {stats.backtracks} value_loss {stats.value_loss_before:.1f}"
            f" -> {stats.value_loss:.1f}"
        )
    ratio = fastest["reference"] / fastest["analytic"]
    print(f"threads={threads} speed-up reference/analytic: {ratio:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--samples", type=int, default=4000)
    args = parser.parse_args()
    for threads in args.threads:
        run(threads, args.repeats, args.samples)


if __name__ == "__main__":
    main()
