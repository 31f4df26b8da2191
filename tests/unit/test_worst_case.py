"""The worst case: every herd against an agent, warm-started attackers, the minimum, the force.

The herd tests run tiny real evaluations (16 x 16 networks, horizon 40); the minimum and
the force where retention reaches a share are pure functions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from worker.rl.checkpoint import load_agent, load_herd
from worker.rl.eval_spec import EvalSpec
from worker.rl.evaluator import Evaluator
from worker.rl.stats import mean_interval
from worker.rl.trainer import HerdTrainer
from worker.rl.worst_adversary import WorstAdversaryTrainer
from worker.rl.worst_case import (
    chosen_force,
    cross_herds,
    crossing,
    foreign_herd,
    held_out_worst_case,
    herd_sweep,
    warm_attack,
    worst_case,
)

SPEC = {
    "episodes": 2,
    "grid": None,
    "noise": 0.0,
    "random_adversary": False,
    "own_herd": False,
    "horizon": 40,
    "num_procs": 1,
}


def _run(path: Path, seed: int, iterations: int) -> str:
    config = tiny_config(herd_size=3, horizon=40, max_force=120.0, adv_fraction=0.25, seed=seed)
    with HerdTrainer(config) as trainer:
        for _ in range(iterations):
            trainer.run_iteration()
        trainer.save_checkpoint(str(path))
    return str(path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """Two tiny ROLAH runs of different seeds, so their normalizers differ."""
    base = tmp_path_factory.mktemp("runs")
    return _run(base / "a.pt", 0, 2), _run(base / "b.pt", 1, 1)


def test_every_herd_is_scored_and_the_retention_is_over_the_undisturbed(
    runs: tuple[str, str],
) -> None:
    agent, other = runs
    out = cross_herds(agent, [agent, other], SPEC)
    assert [h["source"] for h in out["herds"]] == [agent, other]
    for h in out["herds"]:
        assert len(h["members"]) == 3
        assert h["worst_return"] == min(h["members"])
        assert h["retention"] == pytest.approx(h["worst_return"] / out["none"]["mean"])


def test_a_foreign_herd_reads_the_agents_normalized_inputs(runs: tuple[str, str]) -> None:
    agent_path, other = runs
    agent = load_agent(agent_path)
    herd, source = foreign_herd(other, agent)
    raw = load_agent(other)
    centre = (agent.normalizer.mean + raw.normalizer.mean) / 2.0  # inside both clips
    noise = np.random.default_rng(0).normal(size=(5, centre.size)) * 0.01
    obs = (centre + noise).astype(np.float32)
    theirs = torch.from_numpy(raw.normalizer.normalize(obs)).float()
    ours = torch.from_numpy(agent.normalizer.normalize(obs)).float()
    assert not torch.allclose(theirs, ours)  # the two runs' normalizers differ
    original = load_herd(other)[1]
    with torch.no_grad():
        torch.testing.assert_close(herd[1].mean(ours), original.mean(theirs), atol=1e-5, rtol=0)
    assert source.seed == 1


def test_a_warm_started_attacker_starts_as_the_member_it_copies(runs: tuple[str, str]) -> None:
    agent, other = runs
    crosses = cross_herds(agent, [other], SPEC)
    members = crosses["herds"][0]["members"]
    spec = {
        **SPEC,
        "worst_adversary_iterations": 2,
        "worst_adversary_min_iterations": 1,
        "worst_adversary_batch_size": 80,
    }
    warm = warm_attack(agent, [(other, 2), (other, 0)], spec)["warm"]
    # scored before any training, each copy scores as its member did in the crosses
    assert warm["start_returns"] == pytest.approx([members[2], members[0]])
    assert warm["iterations"] == [2, 2]
    assert len(warm["seed_returns"]) == 2


def test_the_trainer_copies_its_start_policies(runs: tuple[str, str]) -> None:
    agent_path, other = runs
    agent = load_agent(agent_path)
    herd, _ = foreign_herd(other, agent)
    ev = Evaluator(agent, EvalSpec.from_dict({**SPEC, "worst_adversary_seeds": 1}))
    try:
        trainer = WorstAdversaryTrainer(ev, 1, 80, start=[herd[2], herd[1]])
        assert len(trainer.herd) == 2
        for got, want in zip(trainer.herd, [herd[2], herd[1]], strict=True):
            for a, b in zip(got.state_dict().values(), want.state_dict().values(), strict=True):
                assert torch.equal(a, b)
        with torch.no_grad():  # a copy: training it leaves the herd alone
            next(trainer.herd[0].parameters()).add_(1.0)
        assert not torch.equal(next(trainer.herd[0].parameters()), next(herd[2].parameters()))
    finally:
        ev.close()


def test_the_worst_case_is_the_minimum_over_every_source() -> None:
    fresh = {"seeds": [0, 1], "seed_returns": [900.0, 950.0]}
    crosses = {
        "herds": [{"source": "h1", "members": [800.0, 700.0]}, {"source": "h2", "members": [750.0]}]
    }
    warm = {
        "warm": {
            "starts": [{"source": "h1", "member": 1}],
            "start_returns": [700.0],
            "seed_returns": [650.0],
        }
    }
    w = worst_case(1000.0, fresh, crosses, warm, {"h1": "RAP 0"})
    assert w["return"] == 650.0 and w["retention"] == pytest.approx(0.65)
    assert w["by"] == "warm-started from RAP 0 member 1"
    assert w["n_tried"] == 2 + 3 + 2
    assert worst_case(1000.0, fresh, crosses, None)["by"] == "h1 member 1"
    assert worst_case(1000.0, fresh, None, None)["by"] == "fresh attacker seed 0"
    with pytest.raises(ValueError):
        worst_case(1000.0, None, None, None)


def test_the_force_where_retention_reaches_a_share() -> None:
    forces = [5.0, 10.0, 20.0, 40.0]
    # halfway (in log F) between 10 and 20 N
    assert crossing(forces, [1.0, 0.8, 0.4, 0.2], 0.6) == pytest.approx(np.sqrt(200.0))
    assert crossing(forces, [1.0, 0.9, 0.8, 0.7], 0.5) is None
    assert crossing(forces, [0.4, 0.3, 0.2, 0.1], 0.5) == 0.0
    seeds = [[1.0, 0.98], [0.85, 0.75], [0.45, 0.35], [0.2, 0.2]]
    pick = chosen_force(forces, [mean_interval(s) for s in seeds], 0.6)
    assert pick["force"] == pytest.approx(crossing(forces, [0.99, 0.8, 0.4, 0.2], 0.6))
    # the lower band falls to the share first, the upper band last
    assert pick["lower"] is not None and pick["upper"] is not None
    assert pick["lower"] <= pick["force"] <= pick["upper"]
    one_seed = chosen_force(forces, [mean_interval([s[0]]) for s in seeds], 0.6)
    assert one_seed["lower"] is None and one_seed["force"] is not None


def test_a_herd_sweep_at_the_herds_own_bound_is_the_cross(runs: tuple[str, str]) -> None:
    agent, other = runs
    members = cross_herds(agent, [other], SPEC)["herds"][0]["members"]
    sweep = herd_sweep(agent, [(other, 2), (other, 0)], [30.0, 300.0], SPEC)  # tiny: 30 N
    at_own, stronger = sweep["points"]
    assert at_own["force_bound"] == 30.0
    assert at_own["members"] == pytest.approx([members[2], members[0]])
    assert at_own["worst_return"] == min(at_own["members"])
    assert stronger["members"] != pytest.approx(at_own["members"])  # the bound is applied
    assert len(stronger["random_returns"]) == SPEC["episodes"]


def test_the_held_out_worst_case_counts_the_members_at_their_re_score() -> None:
    rescore = {
        "none": {"mean": 2000.0},
        "starts": [{"source": "h1", "member": 1}, {"source": "h2", "member": 0}],
        "points": [{"members": [1500.0, 1300.0]}],
    }
    fresh = {"seeds": [0, 1], "seed_returns": [900.0, 800.0]}
    warm = {"warm": {"starts": [{"source": "h1", "member": 1}], "seed_returns": [700.0]}}
    # in the crosses h1's member 1 reached 500 of 1000; re-scored it keeps 0.75 of 2000
    w = held_out_worst_case(1000.0, fresh, rescore, warm, {"h2": "RAP 0"})
    assert w == {"retention": 0.65, "by": "RAP 0 member 0, re-scored"}
    low = {"warm": {"starts": [{"source": "h1", "member": 1}], "seed_returns": [600.0]}}
    assert held_out_worst_case(1000.0, fresh, rescore, low)["by"] == "warm-started from h1 member 1"
    assert held_out_worst_case(1000.0, {"seeds": [3], "seed_returns": [500.0]}, rescore, None) == {
        "retention": 0.5,
        "by": "fresh attacker seed 3",
    }


def test_a_herds_record_does_not_depend_on_the_herds_listed_with_it(
    runs: tuple[str, str],
) -> None:
    """So a herd restored later can be appended to an agent's crosses file
    (benchmarks/worst_case.py extend_crosses) and the file equals one run over all."""
    a, b = runs
    together = cross_herds(a, [a, b], SPEC)["herds"]
    alone = cross_herds(a, [b], SPEC)["herds"]
    assert alone[0]["members"] == together[1]["members"]
    assert alone[0]["returns"] == together[1]["returns"]
