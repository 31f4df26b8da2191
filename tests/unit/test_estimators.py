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
    AgeRewardPrior,
    HazardPrior,
    bin_width,
    discounted_weights,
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


GAMMA = 0.995


def discounted_truth(law: str, rng: np.random.Generator, episodes: int = 20_000) -> float:
    """Monte Carlo over whole episodes of the law: the mean of sum_a gamma^a r(a), with
    bench_estimator's step rewards (1 for the first 50 steps, then 3; the noise has mean 0)."""
    lengths = np.minimum([LAWS[law](rng) for _ in range(episodes)], H)
    reward = np.where(np.arange(H) < 50, 1.0, 3.0)
    cumulative = np.concatenate([[0.0], np.cumsum(GAMMA ** np.arange(H) * reward)])
    return float(cumulative[lengths].mean())


def test_discounted_weights_of_known_hazards() -> None:
    bins = -(-H // bin_width(H))
    assert discounted_weights(np.zeros(bins), H, GAMMA).sum() == pytest.approx(
        (1 - GAMMA**H) / (1 - GAMMA), rel=1e-9
    )
    assert discounted_weights(np.ones(bins), H, GAMMA).sum() == pytest.approx(1.0)
    h = 1 / 300
    q = GAMMA * (1 - h)
    assert discounted_weights(np.full(bins, h), H, GAMMA).sum() == pytest.approx(
        (1 - q**H) / (1 - q), rel=1e-9
    )
    # no discount: the weights add up to E[min(L, H)]
    assert discounted_weights(np.full(bins, h), H, 1.0).sum() == pytest.approx(
        expected_length(np.full(bins, h), H), rel=1e-9
    )


@pytest.mark.parametrize("window", [250, 1000])
@pytest.mark.parametrize(
    "law", ["never falls", "falls near 60", "falls near 300", "mix: 30% fall near 60, else H"]
)
def test_discounted_r_hat_against_monte_carlo_of_whole_episodes(law: str, window: int) -> None:
    """The discounted estimate of a persistent herd's windows, as the trainer runs them,
    against the discounted return of whole episodes; the undiscounted R-hat is off by
    the discount (its ratio to the discounted truth is far from 1)."""
    rng = np.random.default_rng([window, 7])
    truth = discounted_truth(law, rng)
    envs = RenewalEnvs(LAWS[law], 40, rng)
    prior, profile = HazardPrior(H), AgeRewardPrior(H)
    ratios, plain = list[float](), list[float]()
    groups = [np.arange(4 * g, 4 * g + 4) for g in range(10)]
    for w in range(23):
        rollout = envs.window(window)
        ages = step_ages(rollout)
        assert rollout.terminated is not None and rollout.rewards is not None
        prior.observe(ages, rollout.terminated)
        profile.observe(ages, rollout.rewards)
        if w < 3:
            continue
        for c in groups:
            a = ages[:, c]
            ratios.append(estimate_return(rollout, c, H, prior, a, GAMMA, profile) / truth)
            plain.append(estimate_return(rollout, c, H, prior, a) / truth)
    assert 0.95 <= float(np.mean(ratios)) <= 1.05, np.mean(ratios)
    assert float(np.mean(plain)) > 1.1  # what it estimates is not the discounted return


def test_discounted_r_hat_of_members_at_different_reward_levels() -> None:
    """Half the herd earns half the reward per step: each member's discounted estimate
    keeps its own level where its window leaves age bins empty (the herd's age profile is
    scaled to the member, not copied), windows of 250 steps that never fall."""
    rng = np.random.default_rng(23)
    truth = discounted_truth("never falls", rng)
    envs = RenewalEnvs(LAWS["never falls"], 40, rng)
    prior, profile = HazardPrior(H), AgeRewardPrior(H)
    ratios: dict[float, list[float]] = {0.5: [], 1.0: []}
    for w in range(23):
        rollout = envs.window(250)
        assert rollout.terminated is not None and rollout.rewards is not None
        rollout.rewards[:, :20] *= 0.5
        ages = step_ages(rollout)
        prior.observe(ages, rollout.terminated)
        profile.observe(ages, rollout.rewards)
        for g in range(10) if w >= 3 else ():
            c, level = np.arange(4 * g, 4 * g + 4), 0.5 if g < 5 else 1.0
            est = estimate_return(rollout, c, H, prior, ages[:, c], GAMMA, profile)
            ratios[level].append(est / (level * truth))
    for level, r in ratios.items():
        assert 0.97 <= float(np.mean(r)) <= 1.03, (level, np.mean(r))
