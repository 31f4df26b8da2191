"""The simulated power of the decision rule (worker/rl/power.py, simulated_power): Welch's
test per endpoint, Holm over the family, against answers known without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worker.rl.power import (
    SIM_RUNS,
    Endpoint,
    holm_rejects,
    simulate_rule,
    simulated_power,
    t_power,
)
from worker.rl.stats import holm, t_two_sided_p, t_two_sided_p_many, welch_test

MC = 3.0 * math.sqrt(0.25 / SIM_RUNS)
"""Three standard errors of a simulated chance at its widest (p = 0.5): about 0.024."""


def test_vector_p_values_are_the_scalar_ones() -> None:
    rng = np.random.default_rng(1)
    t, df = rng.normal(0.0, 4.0, 500), rng.uniform(0.5, 60.0, 500)
    expected = [t_two_sided_p(a, b) for a, b in zip(t, df, strict=True)]
    assert t_two_sided_p_many(t, df) == pytest.approx(expected, rel=1e-12, abs=1e-15)
    with pytest.raises(ValueError):
        t_two_sided_p_many(np.array([1.0]), np.array([0.0]))


def test_holm_rejects_what_holm_s_adjusted_p_rejects() -> None:
    rng = np.random.default_rng(2)
    p = rng.uniform(0.0, 0.08, (300, 5)) ** 1.5
    expected = np.array([[q <= 0.05 for q in holm(list(row))] for row in p])
    assert (holm_rejects(p) == expected).all()


def test_no_difference_is_found_at_about_the_level() -> None:
    (power,) = simulate_rule([Endpoint("env", "a", 0.0, 1.0, 1.0)], 10)
    assert power == pytest.approx(0.05, abs=MC / 2)  # Welch's test keeps its level


@pytest.mark.parametrize(("delta", "sd"), [(0.8, 1.0), (0.2, 0.25)])
def test_at_twenty_seeds_a_single_endpoint_has_the_noncentral_t_power(
    delta: float, sd: float
) -> None:
    """Equal n and spread: Welch's test is nearly the pooled t test, whose power is the
    noncentral t's (t_power) to within a few thousandths at 20 seeds a side."""
    (power,) = simulate_rule([Endpoint("env", "a", delta, sd, sd)], 20)
    assert power == pytest.approx(t_power(delta, sd, 20), abs=MC)


def test_with_few_seeds_welch_finds_less_than_the_pooled_test() -> None:
    (power,) = simulate_rule([Endpoint("env", "a", 1.0, 0.5, 0.5)], 3)
    assert power < t_power(1.0, 0.5, 3) - 0.05  # df 2 to 4 instead of 4


def test_holm_costs_power_only_when_the_family_shares_it() -> None:
    """A moderate endpoint beside a sure one is tested at alpha (Holm's second step), beside
    three null ones at about alpha / 4 (its first), and alone in its env's family
    (holm-env) at alpha whatever the other envs hold."""
    moderate = Endpoint("hopper", "a", 0.5, 0.3, 0.3)
    sure = Endpoint("walker", "b", 50.0, 0.3, 0.3)
    nulls = [Endpoint("walker", m, 0.0, 0.3, 0.3) for m in "cde"]
    alone = t_power(0.5, 0.3, 8)
    assert simulate_rule([moderate, sure], 8)[0] == pytest.approx(alone, abs=MC)
    with_nulls = simulate_rule([moderate, *nulls], 8)[0]
    assert with_nulls == pytest.approx(t_power(0.5, 0.3, 8, 0.05 / 4), abs=MC + 0.02)
    assert with_nulls < alone - 0.1
    per_env = simulate_rule([moderate, *nulls], 8, correction="holm-env")[0]
    assert per_env == pytest.approx(alone, abs=MC)


def test_the_simulation_is_the_stats_module_s_rule_draw_for_draw() -> None:
    """The same draws, decided by stats.welch_test and stats.holm one study at a time."""
    endpoints = [
        Endpoint("hopper", "a", 0.3, 0.2, 0.4),
        Endpoint("hopper", "b", 0.1, 0.2, 0.1),
        Endpoint("walker", "a", 0.2, 0.3, 0.3),
    ]
    n, runs = 4, 300
    rng = np.random.default_rng([0, n])
    ref = {g: rng.standard_normal((runs, n)) for g in ("hopper", "walker")}
    others = [rng.standard_normal((runs, n)) * e.sd_method - e.effect for e in endpoints]
    found = np.zeros((runs, 3))
    for r in range(runs):
        tests = [
            welch_test(ref[e.group][r] * e.sd_reference, others[i][r])
            for i, e in enumerate(endpoints)
        ]
        adjusted = holm([t.p for t in tests])
        found[r] = [q <= 0.05 and t.diff > 0 for q, t in zip(adjusted, tests, strict=True)]
    assert simulate_rule(endpoints, n, runs=runs) == pytest.approx(list(found.mean(axis=0)))


def test_simulated_power_grows_to_the_fewest_seeds_reaching_80_percent() -> None:
    endpoints = [Endpoint("env", "a", 0.34, 0.1, 0.1), Endpoint("env", "b", 0.01, 0.1, 0.1)]
    result = simulated_power(endpoints)
    assert result.seeds == tuple(range(2, 21))
    strong, weak = result.power
    assert strong[-1] == 1.0 and result.needed[1] is None and max(weak) < 0.3
    first = result.needed[0]
    assert first is not None
    assert strong[first - 2] >= 0.8 > strong[first - 3]
    assert simulated_power(endpoints) == result  # a fixed seed: the same numbers each time
