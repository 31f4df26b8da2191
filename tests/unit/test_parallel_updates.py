"""Independent updates on parallel threads (worker/rl/parallel_updates.py) give, bit for bit,
what running them one after another on one torch thread gives; the trainer's iterations with
two update cores equal a serial reference, and stay deterministic."""

from __future__ import annotations

import functools

import pytest
import torch

from tests.helpers.configs import tiny_config
from worker.rl.batches import torch_threads
from worker.rl.networks import GaussianMLPPolicy, ValueMLP
from worker.rl.optim import TRPO, PolicyBatch, TRPOConfig
from worker.rl.parallel_updates import run_updates
from worker.rl.trainer import HerdTrainer


def _update(seed: int) -> tuple[TRPO, PolicyBatch]:
    torch.manual_seed(seed)
    policy, value = GaussianMLPPolicy(11, 2, (64, 64)), ValueMLP(11, (64, 64))
    g = torch.Generator().manual_seed(100 + seed)
    n = 600
    batch = PolicyBatch(
        torch.randn(n, 11, generator=g),
        torch.randn(n, 2, generator=g),
        torch.randn(n, generator=g),
        torch.randn(n, generator=g),
    )
    return TRPO(policy, value, TRPOConfig(), seed), batch


def _params(opt: TRPO) -> list[torch.Tensor]:
    return [p.detach().clone() for p in [*opt.policy.parameters(), *opt.value_fn.parameters()]]


def test_parallel_updates_equal_serial_ones_on_one_thread() -> None:
    serial = [_update(s) for s in range(3)]
    with torch_threads(1):
        expected = [opt.update(b) for opt, b in serial]
    parallel = [_update(s) for s in range(3)]
    before = torch.get_num_threads()
    got = run_updates([functools.partial(opt.update, b) for opt, b in parallel], threads=2)
    assert torch.get_num_threads() == before  # restored
    assert [s.to_dict() for s in got] == [s.to_dict() for s in expected]  # in order
    for (a, _), (b, _) in zip(serial, parallel, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(_params(a), _params(b), strict=True))


def test_an_exception_of_one_update_is_raised() -> None:
    def boom() -> int:
        raise ValueError("update failed")

    with pytest.raises(ValueError, match="update failed"):
        run_updates([lambda: 1, boom], threads=2)


def _run(method: str, threads: int, iterations: int = 2) -> list[torch.Tensor]:
    config = tiny_config(method=method, herd_size=3, worst_k=2, iterations=iterations)
    with HerdTrainer(config, num_procs=1) as trainer:
        trainer.update_threads = threads  # the updates' cores, not the rollout processes
        for _ in range(iterations):
            trainer.run_iteration()
        return [p.detach().clone() for p in trainer.agent.parameters()] + [
            p.detach().clone() for m in trainer.herd for p in m.parameters()
        ]


@pytest.mark.parametrize("method", ["rolah", "rap"])
def test_a_trainer_with_two_update_threads_equals_one_after_another(method: str) -> None:
    reference = _run(method, threads=1)  # one after another, one torch thread
    parallel = _run(method, threads=2)
    again = _run(method, threads=2)
    assert all(torch.equal(a, b) for a, b in zip(reference, parallel, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(parallel, again, strict=True))
