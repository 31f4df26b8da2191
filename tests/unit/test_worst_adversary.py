"""The worst adversary's early stopping and scoring, self-cross-validation and the herd gap.

The stopping rule is a pure function of the curve; the rest runs tiny real evaluations
(16 x 16 networks, horizon 40, a few iterations of 160 steps).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from worker.rl.checkpoint import Agent, build_policy
from worker.rl.eval_spec import EvalSpec
from worker.rl.evaluation import evaluate_checkpoint
from worker.rl.evaluator import Evaluator, Progress, make_normalization, score_adversaries
from worker.rl.networks import RunningNormalizer
from worker.rl.trainer import HerdTrainer
from worker.rl.worst_adversary import (
    StopRule,
    WorstAdversaryTrainer,
    run_worst_adversary,
    should_stop,
    smoothed,
)

RULE = StopRule(max_iterations=200, min_iterations=20, patience=15, window=5, min_delta=0.01)


def noisy(curve: np.ndarray, seed: int = 0) -> list[float]:
    return (curve + np.random.default_rng(seed).normal(0.0, 15.0, curve.size)).tolist()


def first_stop(curve: list[float], rule: StopRule) -> tuple[int, str | None]:
    """Iterations trained and the reason, running the rule after every iteration."""
    for n in range(1, len(curve) + 1):
        why = should_stop(curve[:n], rule)
        if why is not None:
            return n, why
    return len(curve), None


def test_smoothing_is_a_trailing_moving_average() -> None:
    np.testing.assert_allclose(smoothed([4.0, 2.0, 6.0, 0.0], 2), [4.0, 3.0, 4.0, 3.0])
    np.testing.assert_allclose(smoothed([1.0, 2.0], 5), [1.0, 1.5])


def test_early_stopping_stops_on_a_curve_that_flattens() -> None:
    # falls from 3000 to 1500 over 40 iterations, then flat (with noise) for 160 more
    t = np.arange(200)
    curve = noisy(np.where(t < 40, 3000.0 - 37.5 * t, 1500.0))
    n, why = first_stop(curve, RULE)
    assert why == "plateau"
    # not before the fall ends, and within about two patiences of it (a smoothed value a
    # margin below the last low can still come while the moving average catches up)
    assert 40 + RULE.window <= n <= 40 + RULE.window + 2 * RULE.patience


def test_early_stopping_continues_on_a_curve_that_falls() -> None:
    t = np.arange(200)
    curve = noisy(3000.0 - 10.0 * t)  # still falling after 200 iterations: the budget ends it
    assert first_stop(curve, RULE) == (200, "budget")
    assert should_stop(curve[:199], RULE) is None


def test_early_stopping_waits_for_min_iterations_and_patience_zero_never_stops() -> None:
    flat = [1000.0] * 60
    assert first_stop(flat, RULE) == (RULE.min_iterations, "plateau")
    never = StopRule(max_iterations=60, min_iterations=1, patience=0, window=5, min_delta=0.01)
    assert first_stop(flat, never) == (60, "budget")


def tiny_agent() -> Agent:
    config = tiny_config(horizon=40)
    torch.manual_seed(0)
    policy = build_policy(config)
    return Agent(policy, RunningNormalizer(policy.obs_dim), config, 0)


def budget(n: int) -> StopRule:
    """Train exactly n iterations."""
    return StopRule(max_iterations=n, min_iterations=1, patience=0, window=1, min_delta=0.0)


def test_the_spec_names_the_scoring() -> None:
    assert EvalSpec().adversary_action == "lower"
    assert EvalSpec(adversary_lower=False).adversary_action == "mean"
    both_off = EvalSpec(adversary_lower=False, adversary_deterministic=False)
    assert both_off.adversary_action == "sample"
    assert StopRule.from_spec(EvalSpec()).to_dict() == {
        "max_iterations": 200,
        "min_iterations": 50,
        "patience": 20,
        "window": 10,
        "min_delta": 0.01,
    }


def test_scoring_takes_the_lower_of_mean_and_sampled_actions() -> None:
    spec = EvalSpec.from_dict(
        {"episodes": 3, "grid": None, "force_bound": 30.0, "worst_adversary_seeds": 3}
    )
    ev = Evaluator(tiny_agent(), spec)
    norm = make_normalization("reference", "Hopper-v5", 0.0)
    try:
        weights = WorstAdversaryTrainer(ev, 3, 160, budget(2)).weights()
        raw = score_adversaries(ev, weights, 3)
        mean_only = score_adversaries(ev, weights, 3, mode="mean")
        result = run_worst_adversary(ev, norm, Progress(1.0, None), 1.0, budget(2))
    finally:
        ev.close()
    det, sto = np.asarray(raw["deterministic_returns"]), np.asarray(raw["stochastic_returns"])
    assert not np.allclose(det, sto)  # the two scorings differ: the choice matters
    np.testing.assert_allclose(raw["returns"], np.minimum(det, sto))
    assert raw["scored_with"] == [
        "deterministic" if d <= s else "stochastic" for d, s in zip(det, sto, strict=True)
    ]
    assert mean_only["scored_with"] == ["deterministic"] * 3
    assert mean_only["returns"] == raw["deterministic_returns"]
    assert mean_only["stochastic_returns"] is None
    det, sto = np.asarray(result["deterministic_returns"]), np.asarray(result["stochastic_returns"])
    np.testing.assert_allclose(result["seed_returns"], np.minimum(det, sto))
    for s, mode in enumerate(result["scored_with"]):
        kind = np.asarray(result[f"{mode}_episode_returns"][s])
        np.testing.assert_allclose(result["episode_returns"][s], kind)
        assert result["seed_returns"][s] == pytest.approx(kind.mean())
    assert result["worst_return"] == min(result["seed_returns"])
    assert result["stopped"] == ["budget"] * 3 and result["iterations"] == [2, 2, 2]
    assert [len(c) for c in result["training_curves"]] == [2, 2, 2]
    assert result["mean"] == pytest.approx(np.mean(result["seed_returns"]))


def test_a_stopped_seed_leaves_the_collection_the_others_train_on() -> None:
    ev = Evaluator(tiny_agent(), EvalSpec.from_dict({"episodes": 1, "grid": None}))
    try:
        trainer = WorstAdversaryTrainer(ev, 2, 80, budget(4))
        trainer.iteration()
        trainer.stopped[0] = "plateau"
        assert set(trainer.iteration()) == {1}
        assert [len(c) for c in trainer.curves] == [1, 2]
    finally:
        ev.close()


@pytest.fixture(scope="module")
def herd_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> str:
    """An untrained ROLAH run with a herd of 3 (16 x 16 networks), as a checkpoint."""
    path = tmp_path_factory.mktemp("herd") / "iter-000000.pt"
    config = tiny_config(herd_size=3, horizon=40, max_force=120.0, adv_fraction=0.25)
    with HerdTrainer(config) as trainer:
        trainer.save_checkpoint(str(path))
    return str(path)


def test_self_cross_validation_and_the_herd_gap(herd_checkpoint: str, tmp_path: Path) -> None:
    spec = {
        "episodes": 2,
        "grid": None,
        "noise": 0.0,
        "random_adversary": False,
        "worst_adversary_seeds": 2,
        "worst_adversary_iterations": 2,
        "worst_adversary_batch_size": 160,
    }
    results = evaluate_checkpoint(herd_checkpoint, spec, str(tmp_path))
    own = results["disturbances"]["own_herd"]
    assert own["self"] is True and own["source"] == herd_checkpoint
    assert own["herd_size"] == 3 and len(own["members"]) == 3
    assert own["worst_return"] == min(own["members"]) == pytest.approx(own["mean"])
    assert own["force_bound"] == 30.0  # the run's own bound: 120 * 0.25
    worst = results["disturbances"]["worst_adversary"]
    gap = results["herd_gap"]
    assert gap["value"] == pytest.approx(own["worst_return"] - worst["worst_return"])
    assert gap["own_herd_min"] == own["worst_return"]
    assert gap["worst_adversary_min"] == min(worst["seed_returns"])
    assert gap["herd_size"] == 3 and gap["episodes"] == 2
    assert gap["normalized"] == pytest.approx(gap["value"] / 3234.3)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["herd_gap"]["value"] == pytest.approx(gap["value"])
    assert "worst_adversary.png" in results["files"]
    assert (tmp_path / "worst_adversary.png").read_bytes()[:4] == b"\x89PNG"


def test_no_herd_gap_without_a_worst_adversary(herd_checkpoint: str, tmp_path: Path) -> None:
    spec = {"episodes": 1, "grid": None, "noise": 0.0, "random_adversary": False}
    results = evaluate_checkpoint(herd_checkpoint, spec, str(tmp_path))
    assert results["disturbances"]["own_herd"]["herd_size"] == 3
    assert results["herd_gap"]["value"] is None
    assert "worst_adversary" in results["herd_gap"]["reason"]


def test_the_worst_adversary_is_saved_and_scores_as_in_the_results(
    herd_checkpoint: str, tmp_path: Path
) -> None:
    from worker.rl.adversary_archive import load_adversary
    from worker.rl.checkpoint import load_agent

    spec = {
        "episodes": 2,
        "grid": None,
        "noise": 0.0,
        "random_adversary": False,
        "own_herd": False,
        "worst_adversary_seeds": 3,
        "worst_adversary_iterations": 2,
        "worst_adversary_batch_size": 160,
    }
    results = evaluate_checkpoint(herd_checkpoint, spec, str(tmp_path))
    worst = results["disturbances"]["worst_adversary"]
    assert worst["archive"] == "worst_adversary.pt" and "worst_adversary.pt" in results["files"]
    saved = load_adversary(tmp_path / "worst_adversary.pt")
    assert (saved.env_id, saved.bodies) == (results["env_id"], tuple(worst["bodies"]))
    assert saved.force_bound == worst["force_bound"] == 30.0
    assert saved.source["seed"] == worst["seeds"][worst["worst_seed"]]
    # scored alone, it gives the strongest seed's mean-action returns, episode for episode
    ev = Evaluator(load_agent(herd_checkpoint), EvalSpec.from_dict(spec))
    try:
        alone = score_adversaries(ev, ev.pack([saved.policy], saved.normalizer), 1, mode="mean")
    finally:
        ev.close()
    got = alone["deterministic_episode_returns"][0]
    assert got == worst["deterministic_episode_returns"][worst["worst_seed"]]


def _attack(n_seeds: int, num_procs: int) -> dict[str, Any]:
    spec = EvalSpec.from_dict(
        {"episodes": 2, "grid": None, "force_bound": 30.0, "worst_adversary_seeds": n_seeds}
    )
    spec = dataclasses.replace(spec, num_procs=num_procs)
    ev = Evaluator(tiny_agent(), spec)
    norm = make_normalization("reference", "Hopper-v5", 0.0)
    rule = StopRule(max_iterations=8, min_iterations=2, patience=1, window=1, min_delta=0.0)
    try:
        return run_worst_adversary(ev, norm, Progress(1.0, None), 1.0, rule)
    finally:
        ev.close()


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_the_first_seeds_of_a_larger_attack_are_the_smaller_attack() -> None:
    """A herd-gap point's last iteration cuts the run's 10-seed attack to its first n seeds
    (worker/rl/gap_curve.py): that is the n-seed attack itself, bit for bit, even where the
    larger one ran in two rollout processes and its seeds stopped at different times."""
    small, large = _attack(3, 1), _attack(5, 2)
    assert len(set(large["iterations"])) > 1  # seeds leave the collection at different times
    assert large["seeds"][:3] == small["seeds"]
    for key in ("iterations", "stopped", "training_curves", "seed_returns", "episode_returns"):
        assert large[key][:3] == small[key], key
