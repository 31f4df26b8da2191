"""worker/rl/power.py against the quantities it computes: the test's level, textbook
sample sizes, a Monte Carlo of the t test itself, and its own inverses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worker.rl.power import detectable_difference, seeds_needed, t_power
from worker.rl.stats import t_quantile


@pytest.mark.parametrize("n", [2, 3, 5, 10, 64])
@pytest.mark.parametrize("alpha", [0.05, 0.0025])
def test_no_difference_is_found_at_the_level(n: int, alpha: float) -> None:
    assert t_power(0.0, 1.0, n, alpha) == pytest.approx(alpha, rel=1e-6)


@pytest.mark.parametrize(
    ("effect", "n", "expected"),
    # Cohen's (1988) two-sample t power, two-sided alpha 0.05, n a group, effect d
    [(0.5, 64, 0.8015), (0.8, 26, 0.8075), (1.0, 17, 0.8070)],
)
def test_textbook_power(effect: float, n: int, expected: float) -> None:
    assert t_power(effect * 2.0, 2.0, n) == pytest.approx(expected, abs=5e-4)


def _monte_carlo_power(delta: float, sd: float, n: int, reps: int, seed: int) -> float:
    """The pooled two-sample t test run `reps` times on normal seeds, its rejection rate."""
    rng = np.random.default_rng(seed)
    a = rng.normal(delta, sd, size=(reps, n))
    b = rng.normal(0.0, sd, size=(reps, n))
    pooled = np.sqrt((a.var(axis=1, ddof=1) + b.var(axis=1, ddof=1)) / 2.0)
    t = (a.mean(axis=1) - b.mean(axis=1)) / (pooled * math.sqrt(2.0 / n))
    return float(np.mean(np.abs(t) > t_quantile(0.975, 2 * n - 2)))


@pytest.mark.parametrize(("delta", "n"), [(0.15, 3), (0.1, 5), (0.05, 10)])
def test_power_matches_running_the_test(delta: float, n: int) -> None:
    sd, reps = 0.07, 200_000
    simulated = _monte_carlo_power(delta, sd, n, reps, seed=n)
    computed = t_power(delta, sd, n)
    assert 0.1 < computed < 0.99
    assert abs(simulated - computed) < 4.0 * math.sqrt(computed * (1 - computed) / reps)


def test_many_seeds_approach_the_normal_test() -> None:
    delta, sd, n = 0.2, 1.0, 800
    lam = delta / (sd * math.sqrt(2.0 / n))
    normal = 0.5 * math.erfc(-(lam - 1.959964) / math.sqrt(2.0))
    assert t_power(delta, sd, n) == pytest.approx(normal, abs=2e-3)


@pytest.mark.parametrize(("delta", "sd"), [(0.42, 0.15), (0.1, 0.12), (0.03, 0.1)])
def test_seeds_needed_is_the_fewest_with_the_power(delta: float, sd: float) -> None:
    for alpha in (0.05, 0.0025):
        n = seeds_needed(delta, sd, alpha)
        assert n is not None and n >= 2
        assert t_power(delta, sd, n, alpha) >= 0.8
        if n > 2:
            assert t_power(delta, sd, n - 1, alpha) < 0.8


def test_seeds_needed_says_when_no_budget_suffices() -> None:
    assert seeds_needed(0.001, 1.0, most=100) is None
    assert seeds_needed(0.0, 1.0) is None
    assert seeds_needed(10.0, 1.0) == 2


@pytest.mark.parametrize("n", [2, 3, 10])
def test_detectable_difference_inverts_the_power(n: int) -> None:
    d = detectable_difference(0.07, n)
    assert t_power(d, 0.07, n) == pytest.approx(0.8, abs=1e-4)
    assert t_power(0.95 * d, 0.07, n) < 0.8
    assert seeds_needed(d * 1.001, 0.07) == n


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="n >= 2"):
        t_power(0.1, 1.0, 1)
    with pytest.raises(ValueError, match="positive sd"):
        t_power(0.1, 0.0, 3)


def _monte_carlo_paired_power(delta: float, sd: float, n: int, reps: int, seed: int) -> float:
    """Student's paired t test run `reps` times on normal per-seed differences, its
    rejection rate (stats.paired_test's statistic, vectorized)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(delta, sd, size=(reps, n))
    t = d.mean(axis=1) / (d.std(axis=1, ddof=1) / math.sqrt(n))
    return float(np.mean(np.abs(t) > t_quantile(0.975, n - 1)))


@pytest.mark.parametrize("n", [2, 3, 10])
def test_the_paired_test_finds_no_difference_at_the_level(n: int) -> None:
    assert t_power(0.0, 1.0, n, paired=True) == pytest.approx(0.05, rel=1e-6)


@pytest.mark.parametrize(("delta", "n"), [(0.5, 3), (0.3, 5), (0.15, 10)])
def test_paired_power_matches_running_the_paired_test(delta: float, n: int) -> None:
    sd, reps = 0.25, 200_000
    simulated = _monte_carlo_paired_power(delta, sd, n, reps, seed=n)
    computed = t_power(delta, sd, n, paired=True)
    assert 0.1 < computed < 0.99
    assert abs(simulated - computed) < 4.0 * math.sqrt(computed * (1 - computed) / reps)
    # two-sample seeds of sd / sqrt 2, paired independently, have sd_d = sd: the same lam
    # on n - 1 df, not 2n - 2, so the paired test has less power
    assert computed < t_power(delta, sd / math.sqrt(2.0), n)


def test_paired_inverses_invert_the_paired_power() -> None:
    d = detectable_difference(0.25, 3, paired=True)
    assert t_power(d, 0.25, 3, paired=True) == pytest.approx(0.8, abs=1e-4)
    assert seeds_needed(d * 1.001, 0.25, paired=True) == 3
    assert t_power(d, 0.25 / math.sqrt(2.0), 3) > 0.8  # two-sample, independent pairs' sd
