"""benchmarks/herd_spread.py on a real (tiny) ROLAH run: every member plays the same initial
states, the ANOVA is the members' table's, and training's noise is read from the run's own
metrics over the window asked for."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.herd_spread import (
    member_returns,
    ranking_agreement,
    spread_of,
    table_rows,
    training_noise,
)
from tests.helpers.configs import tiny_config
from worker.rl.batches import torch_threads
from worker.rl.checkpoint import atomic_save
from worker.rl.stats import one_way_anova
from worker.rl.trainer import HerdTrainer


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A 3-member ROLAH run of 3 iterations whose last checkpoint's member 1 is a copy of
    member 0 (and an untouched checkpoint of iteration 2 beside it)."""
    run_dir = tmp_path_factory.mktemp("run")
    config = tiny_config("rolah", herd_size=3, iterations=3, horizon=150, envs_per_adversary=2)
    path = run_dir / "checkpoints" / "iter-000003.pt"
    with torch_threads(1), HerdTrainer(config) as trainer:
        records = [trainer.run_iteration().to_dict() for _ in range(2)]
        trainer.save_checkpoint(str(path.with_name("iter-000002.pt")))
        records.append(trainer.run_iteration().to_dict())
        trainer.save_checkpoint(str(path))
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    archive = torch.load(path, weights_only=True)  # as stored (load_checkpoint parses config)
    archive["herd"][1] = archive["herd"][0]
    atomic_save(path, archive)
    yield path


def test_members_play_the_same_initial_states(run: Path) -> None:
    tables, agent = member_returns(str(run), episodes=3)
    assert agent.iteration == 3
    assert {k: t.shape for k, t in tables.items()} == {"sampled": (3, 3), "mean": (3, 3)}
    # a copied member acting on its mean action meets exactly what the original met
    np.testing.assert_array_equal(tables["mean"][0], tables["mean"][1])
    assert np.all(tables["sampled"] > 0) and np.all(np.isfinite(tables["sampled"]))


def test_the_spread_is_the_tables_anova_beside_the_runs_noise(run: Path) -> None:
    out = spread_of(str(run), episodes=3, window=2)
    tables, _ = member_returns(str(run), episodes=3)
    for kind, table in tables.items():
        want = one_way_anova(table)
        assert out[kind]["f"] == pytest.approx(want.f) and out[kind]["p"] == pytest.approx(want.p)
        np.testing.assert_allclose(out[kind]["member_means"], table.mean(axis=1))
        error = out["training"]["rhat_error"]
        assert out[kind]["signal_over_noise"] == pytest.approx(want.between_sd / error)
    records = [json.loads(line) for line in (run.parent.parent / "metrics.jsonl").open()]
    last_two = [np.mean(r["adversary_return_errors"]) for r in records[1:]]
    assert out["training"]["iterations"] == 2
    assert out["training"]["rhat_error"] == pytest.approx(float(np.mean(last_two)))
    assert out["training"]["next_rhat"] is None  # the run ended at the checkpoint
    assert out["mean"]["rank_correlation"] is None
    assert len(table_rows([out])) == 2 + 2  # header, rule, one row per kind of action
    went_on = spread_of(str(run.with_name("iter-000002.pt")), episodes=3, window=2)
    assert went_on["training"]["next_rhat"] == records[2]["adversary_returns_before"]
    assert -1.0 <= went_on["sampled"]["rank_correlation"] <= 1.0
    assert went_on["sampled"]["worst_k_overlap"] in (0.0, 1.0)  # k = 1


def test_training_noise_without_errors_or_records(tmp_path: Path) -> None:
    records = [
        {"iteration": 1, "adversary_returns": [1.0, 3.0], "adversary_return_errors": [None, 1.0]},
        {"iteration": 2, "adversary_returns": [1.0, 5.0], "adversary_return_errors": [2.0, 4.0]},
        {"iteration": 3, "adversary_returns": [0.0, 0.0], "adversary_return_errors": [1.0, 1.0]},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    noise = training_noise(tmp_path, iteration=2, window=5)  # iteration 3 is past the checkpoint
    assert noise["iterations"] == 2.0 and noise["rhat_error"] == 3.0
    assert noise["rhat_spread"] == 1.5
    assert noise["next_rhat"] is None  # iteration 3 logged no adversary-phase R-hat
    records[2]["adversary_returns_before"] = [2.0, 1.0]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert training_noise(tmp_path, iteration=2, window=5)["next_rhat"] == [2.0, 1.0]
    assert training_noise(tmp_path / "absent", 2, 5)["rhat_error"] is None


def test_ranking_agreement_by_hand() -> None:
    means = np.array([10.0, 40.0, 20.0, 30.0])  # Monte Carlo's two lowest: members 0 and 2
    same = ranking_agreement([1.0, 9.0, 2.0, 5.0], 2, means)
    assert same == {"rank_correlation": pytest.approx(1.0), "worst_k_overlap": 1.0}
    reversed_ = ranking_agreement([9.0, 1.0, 5.0, 2.0], 2, means)
    assert reversed_ == {"rank_correlation": pytest.approx(-1.0), "worst_k_overlap": 0.0}
    half = ranking_agreement([1.0, 2.0, 9.0, 5.0], 2, means)  # picks 0 and 1: only 0 is low
    assert half["worst_k_overlap"] == 0.5
    assert ranking_agreement(None, 2, means) == {"rank_correlation": None, "worst_k_overlap": None}
    assert ranking_agreement([1.0, 2.0], 2, means)["rank_correlation"] is None  # another herd
