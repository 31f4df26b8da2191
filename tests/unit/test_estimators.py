"""R-hat against the Monte-Carlo return of whole episodes of the same policies.

Fixed policies are stood in for by renewal processes with known episode-length
laws (benchmarks/bench_estimator.py): every law's true return is a Monte-Carlo
mean over 20,000 whole episodes, and the herd runs persistently as the trainer
runs it, windows of 100 to 1,000 steps per env.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_estimator import LAWS, H, RenewalEnvs, herd_ratios, summary, true_return
from worker.rl.estimators import (
    HazardPrior,
    bin_width,
    estimate_return,
    expected_length,
    jackknife_error,
    step_ages,
)


def test_step_ages_match_the_episode_counters() -> None:
    rng = np.random.default_rng(3)
    envs = RenewalEnvs(LAWS["falls near 60"], 6, rng)
    start = envs.age.copy()
    rollout = envs.window(250)
    ages = step_ages(rollout)
    assert rollout.terminated is not None and rollout.truncated is not None
    np.testing.assert_array_equal(ages[0], start)
    ends = rollout.terminated | rollout.truncated
    # within an episode the age grows by one per step; after an end it restarts at 0
    np.testing.assert_array_equal(ages[1:][ends[:-1]], 0)
    np.testing.assert_array_equal(ages[1:][~ends[:-1]], ages[:-1][~ends[:-1]] + 1)
    np.testing.assert_array_equal(ages[-1] + 1 - ends[-1] * (ages[-1] + 1), rollout.partial_lengths)


def test_expected_length_of_known_hazards() -> None:
    bins = -(-H // bin_width(H))
    assert expected_length(np.zeros(bins), H) == pytest.approx(H)
    assert expected_length(np.ones(bins), H) == pytest.approx(1.0)
    h = 1 / 300
    geometric = (1 - (1 - h) ** H) / h  # E[min(L, H)] for a constant hazard
    assert expected_length(np.full(bins, h), H) == pytest.approx(geometric, rel=1e-9)
    for tiny in (1e-20, 1e-16, 1e-13):  # a long train's decayed prior: still H, not 0 or > H
        assert expected_length(np.full(bins, tiny), H) == pytest.approx(H, rel=1e-9)


def test_r_hat_after_a_long_train_whose_falls_stopped() -> None:
    """A long train, as the paper study's: for 100 collections the agent falls at any age
    (constant hazard), then never again for 200 more. The prior's old falls decay to
    hazards near 1e-20 in every age bin; R-hat must still be the return of whole episodes
    (Monte Carlo), not lose the bins to rounding (it fell to a few percent of it before)."""
    rng = np.random.default_rng(11)
    envs = RenewalEnvs(LAWS["constant hazard, mean 300"], 8, rng)
    prior, ratios = HazardPrior(H), list[float]()
    truth = true_return(LAWS["never falls"], rng)
    for w in range(300):
        if w == 100:
            envs.law = LAWS["never falls"]
        rollout = envs.window(250)
        ages = step_ages(rollout)
        assert rollout.terminated is not None
        prior.observe(ages, rollout.terminated)
        if w >= 280:
            ratios.extend(
                estimate_return(rollout, cols, H, prior, ages[:, cols]) / truth
                for cols in (np.arange(0, 4), np.arange(4, 8))
            )
    assert 0 < prior.hazard().max() < 1e-12  # the regime: tiny, not zero
    assert 0.97 <= float(np.mean(ratios)) <= 1.03, ratios


def test_an_empty_prior_has_no_hazard_and_a_prior_survives_its_state() -> None:
    prior = HazardPrior(H)
    assert not prior.hazard().any()
    envs = RenewalEnvs(LAWS["falls near 60"], 4, np.random.default_rng(1))
    rollout = envs.window(250)
    assert rollout.terminated is not None
    prior.observe(step_ages(rollout), rollout.terminated)
    assert prior.hazard().any()
    restored = HazardPrior(H)
    restored.load_state_dict(prior.state_dict())
    np.testing.assert_array_equal(restored.hazard(), prior.hazard())


@pytest.mark.parametrize("window", [100, 250, 334, 1000])
@pytest.mark.parametrize(
    "law", ["never falls", "falls near 60", "falls near 300", "mix: 30% fall near 60, else H"]
)
def test_r_hat_mean_ratio_to_monte_carlo(law: str, window: int) -> None:
    ratios = herd_ratios(LAWS[law], window, np.random.default_rng(window))
    new = summary(ratios["new"])
    print(f"{law} N={window}: new {new}, old {summary(ratios['old'])}")
    assert 0.95 <= new["mean"] <= 1.05, new


def test_the_old_estimator_depended_on_where_cuts_fall() -> None:
    """The bug this module fixes: an agent that never falls, windows shorter than H."""
    ratios = herd_ratios(LAWS["never falls"], 250, np.random.default_rng(0))
    assert summary(ratios["old"])["mean"] < 0.9
    assert summary(ratios["old"])["p5"] < 0.5
    assert summary(ratios["new"])["p5"] > 0.9


def test_jackknife_error_matches_the_spread_of_identical_members() -> None:
    """Ten members with one law: their estimates scatter by about their own standard error."""
    rng = np.random.default_rng(5)
    envs = RenewalEnvs(LAWS["falls near 300"], 40, rng)
    prior = HazardPrior(H)
    z = []
    for _ in range(20):
        rollout = envs.window(250)
        ages = step_ages(rollout)
        assert rollout.terminated is not None
        prior.observe(ages, rollout.terminated)
        groups = [np.arange(4 * g, 4 * g + 4) for g in range(10)]
        est = [estimate_return(rollout, c, H, prior, ages[:, c]) for c in groups]
        err = [jackknife_error(rollout, c, H, prior, ages[:, c]) for c in groups]
        z.extend((np.array(est) - np.mean(est)) / np.array(err))
    # the jackknife of 4 envs is rough, so a wide band: far from 0 (no noise seen)
    # and from the 3+ of an estimator whose spread exceeds its own noise
    assert 0.5 < float(np.std(z)) < 2.0
