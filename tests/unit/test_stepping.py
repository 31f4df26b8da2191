"""The engine's policy products give an env's row the same bits whatever batch it is in
(worker/rl/stepping.py ROW_BLOCK): alone, among a few, or among many; in the agent's addmm
or the herd's stacked baddbmm."""

from __future__ import annotations

import torch

from worker.rl.networks import GaussianMLPPolicy
from worker.rl.stepping import ROW_BLOCK, _agent_mean, _layers_mean, padded_rows


def _layers(policy: GaussianMLPPolicy) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(torch.from_numpy(W), torch.from_numpy(b)) for W, b in policy.mlp_weights()]


def test_padded_rows_appends_zeros_up_to_a_multiple_of_the_block() -> None:
    x = torch.ones(2, 3)
    p = padded_rows(x)
    assert p.shape == (ROW_BLOCK, 3) and (p[:2] == 1).all() and (p[2:] == 0).all()
    assert padded_rows(torch.ones(ROW_BLOCK + 1, 3)).shape == (2 * ROW_BLOCK, 3)
    assert padded_rows(torch.ones(2 * ROW_BLOCK, 3)).shape == (2 * ROW_BLOCK, 3)
    assert padded_rows(torch.ones(5, 1, 3), dim=1).shape == (5, ROW_BLOCK, 3)


def test_a_row_gets_the_same_bits_in_any_batch() -> None:
    torch.manual_seed(0)
    agent = GaussianMLPPolicy(11, 3, (256, 256, 256))
    layers = _layers(agent)
    obs = torch.randn(64, 11)
    every = _agent_mean(layers, obs)
    for start in (0, 3, 10):
        for n in (1, 2, 3, 4, 5, 7, 18, 41):
            got = _agent_mean(layers, obs[start : start + n])
            assert torch.equal(got, every[start : start + n]), (start, n)


def test_a_member_gets_the_same_bits_alone_as_in_its_herd() -> None:
    torch.manual_seed(1)
    herd = [GaussianMLPPolicy(11, 2, (64, 64)) for _ in range(3)]
    per = [_layers(p) for p in herd]
    stacked = [
        (torch.stack([p[i][0] for p in per]), torch.stack([p[i][1] for p in per])[:, None])
        for i in range(len(per[0]))
    ]
    obs = torch.randn(3, 8, 11)
    for c in (1, 2, 3, 5, 8):
        together = _layers_mean(stacked, obs[:, :c], batched=True)
        for g in range(3):
            alone = _layers_mean(per[g], obs[g, :c], batched=False)
            assert torch.equal(together[g], alone), (c, g)
            assert torch.equal(alone[:1], _layers_mean(per[g], obs[g, :1], batched=False))
