"""How many seeds a comparison needs: the power of the t test over seeds.

A planning calculation for the reports (benchmarks/paper_page.py, "How many seeds would
decide it"): two methods with n seeds each, per-seed values with a common standard
deviation sd, the two-sided t test at level alpha. The pooled-variance test (df = 2n - 2)
stands in for the reports' Welch test, which it equals when the two sides have equal n and
equal spread. Its statistic under a true difference delta is a noncentral t,

    T' = (Z + lam) / S,   lam = delta / (sd sqrt(2 / n)),   df S^2 ~ chi^2(df),

so the power is the chance that |T'| passes the critical t_{df, 1 - alpha/2} = c:

    P(|T'| > c) = E_S[ Q(c S - lam) + Phi(-c S - lam) ]

(Phi the standard normal cdf, Q = 1 - Phi), an expectation over S computed by Simpson's rule
in log(chi^2), where the integrand is smooth and falls off at both ends. Student's paired
t over n pairs (`paired`: the held-out herds test, worker/rl/study/heldout.py) is the
one-sample test of the per-seed differences, whose spread sd_d gives df = n - 1 and
lam = delta / (sd_d / sqrt(n)) in the same integral. Tests:
tests/unit/test_power.py (the level at delta = 0, a textbook value, Monte Carlo).

`simulated_power` sizes the rule a report actually decides by instead: Welch's test per
comparison and Holm over the declared family (a study's primary endpoints), simulated
with normal per-seed values at each side's own spread, the reference method's draw
shared by the comparisons of one env (tests/unit/test_power_simulation.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from worker.rl.stats import ALPHA, t_quantile, t_two_sided_p_many

POWER = 0.8
"""The conventional power a planned comparison is sized for."""
MAX_SEEDS = 1000
_GRID = 801
_erfc = np.frompyfunc(math.erfc, 1, 1)


def _phi(x: np.ndarray) -> np.ndarray:
    """The standard normal cdf, elementwise."""
    return 0.5 * _erfc(-x / math.sqrt(2.0)).astype(np.float64)


@lru_cache(maxsize=64)
def _chi2_nodes(df: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes v and Simpson weights w (summing to about 1) for E[g(V)], V ~ chi^2(df), in
    u = log v: the weight of a node is the density of u there times Simpson's weight."""
    hi = math.log(df + 14.0 * math.sqrt(2.0 * df) + 40.0)
    lo = math.log(min(1e-10 * df, 10.0 ** (-24.0 / df)))  # P(V < e^lo) ~ e^(lo df/2)
    u = np.linspace(lo, hi, _GRID)
    log_density = (df / 2.0) * u - np.exp(u) / 2.0 - (df / 2.0) * math.log(2.0)
    density = np.exp(log_density - math.lgamma(df / 2.0))
    simpson = np.ones(_GRID)
    simpson[1:-1:2], simpson[2:-1:2] = 4.0, 2.0
    nodes, weights = np.exp(u), density * simpson * (u[1] - u[0]) / 3.0
    nodes.setflags(write=False)  # cached: shared by every call with this df
    weights.setflags(write=False)
    return nodes, weights


def t_power(delta: float, sd: float, n: int, alpha: float = ALPHA, paired: bool = False) -> float:
    """The chance that the two-sided t test at `alpha`, n seeds a side, finds a true
    difference `delta` between two methods whose per-seed values spread by `sd`. With
    `paired`, Student's paired t over n pairs (stats.paired_test): `sd` is then the spread
    of the per-seed differences, df = n - 1 and lam = delta / (sd / sqrt(n))."""
    if n < 2:
        raise ValueError(f"t_power needs n >= 2 seeds a side, got {n}")
    if not sd > 0.0:
        raise ValueError(f"t_power needs a positive sd, got {sd}")
    df = n - 1 if paired else 2 * n - 2
    lam = abs(delta) / (sd * math.sqrt((1.0 if paired else 2.0) / n))
    c = t_quantile(1.0 - alpha / 2.0, df)
    v, w = _chi2_nodes(df)
    s = np.sqrt(v / df)
    reject = (1.0 - _phi(c * s - lam)) + _phi(-c * s - lam)
    return float(min(1.0, max(0.0, np.dot(w, reject))))


def seeds_needed(
    delta: float,
    sd: float,
    alpha: float = ALPHA,
    power: float = POWER,
    most: int = MAX_SEEDS,
    paired: bool = False,
) -> int | None:
    """The fewest seeds a side (>= 2; pairs, `paired`) whose test finds `delta` with at
    least `power`; None when even `most` seeds fall short (power grows with n, so bisection
    finds it)."""
    if delta == 0.0 or t_power(delta, sd, most, alpha, paired) < power:
        return None
    lo, hi = 1, most  # t_power(lo) < power (or lo = 1, no test), t_power(hi) >= power
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if mid >= 2 and t_power(delta, sd, mid, alpha, paired) >= power:
            hi = mid
        else:
            lo = mid
    return hi


def detectable_difference(
    sd: float, n: int, alpha: float = ALPHA, power: float = POWER, paired: bool = False
) -> float:
    """The smallest true difference the test with n seeds a side (n pairs, `paired`) finds
    with `power` (bisection on delta, which the power grows with)."""
    lo, hi = 0.0, sd
    while t_power(hi, sd, n, alpha, paired) < power:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-6 * sd:
        mid = 0.5 * (lo + hi)
        if t_power(mid, sd, n, alpha, paired) < power:
            lo = mid
        else:
            hi = mid
    return hi


# -- the decision rule, simulated ------------------------------------------------------

SIM_SEED = 0
SIM_RUNS = 4000
"""Simulated studies per seed count: a power near 0.8 to about +-0.012 (two standard
errors, sqrt(0.8 * 0.2 / 4000)), in a few seconds for a family of twelve."""
SIM_SEEDS = tuple(range(2, 21))


@dataclass(frozen=True)
class Endpoint:
    """One comparison of a family: `reference` minus `method` in `group` (an env: its
    endpoints share the reference method's seeds), a true difference `effect` (0: none
    given, the comparison is a null one in the family) and each side's spread over seeds."""

    group: str
    method: str
    effect: float
    sd_reference: float
    sd_method: float


def _welch_p(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Welch's two-sided p and the difference of the means, per row of (runs, n) samples."""
    n_a, n_b = a.shape[1], b.shape[1]
    va, vb = a.var(axis=1, ddof=1) / n_a, b.var(axis=1, ddof=1) / n_b
    diff = a.mean(axis=1) - b.mean(axis=1)
    df = (va + vb) ** 2 / (va * va / (n_a - 1) + vb * vb / (n_b - 1))
    return t_two_sided_p_many(diff / np.sqrt(va + vb), df), diff


def holm_rejects(p: np.ndarray, alpha: float = ALPHA) -> np.ndarray:
    """Holm's step-down over each row of a (runs, K) array of p-values: which tests it
    rejects at family-wise level alpha (stats.holm's p_adj <= alpha, row by row)."""
    k = p.shape[1]
    order = np.argsort(p, axis=1, kind="stable")
    ranked = np.take_along_axis(p, order, axis=1) <= alpha / (k - np.arange(k))
    out = np.empty_like(ranked)
    np.put_along_axis(out, order, np.cumprod(ranked, axis=1).astype(bool), axis=1)
    return out


def _families(endpoints: Sequence[Endpoint], correction: str) -> list[list[int]]:
    if correction == "holm-study":
        return [list(range(len(endpoints)))]
    if correction != "holm-env":
        raise ValueError(f"correction must be 'holm-study' or 'holm-env', got {correction!r}")
    groups = dict.fromkeys(e.group for e in endpoints)
    return [[i for i, e in enumerate(endpoints) if e.group == g] for g in groups]


def simulate_rule(
    endpoints: Sequence[Endpoint],
    n: int,
    alpha: float = ALPHA,
    correction: str = "holm-study",
    runs: int = SIM_RUNS,
    seed: int = SIM_SEED,
) -> list[float]:
    """The chance of each endpoint being found with n seeds a side: normal per-seed values
    at the endpoints' spreads and true differences, one draw of the reference method per
    group shared by its endpoints (as in the study), Welch's test per endpoint, Holm over
    each family (`correction`), found = rejected with the true difference's sign (a null
    endpoint: rejected either way). Deterministic: numpy's default_rng([seed, n])."""
    if n < 2:
        raise ValueError(f"simulate_rule needs n >= 2 seeds a side, got {n}")
    rng = np.random.default_rng([seed, n])
    reference = {
        g: rng.standard_normal((runs, n)) for g in dict.fromkeys(e.group for e in endpoints)
    }
    p = np.empty((runs, len(endpoints)))
    sign = np.empty_like(p)
    for i, e in enumerate(endpoints):
        a = reference[e.group] * e.sd_reference
        b = rng.standard_normal((runs, n)) * e.sd_method - e.effect
        p[:, i], diff = _welch_p(a, b)
        sign[:, i] = np.sign(diff) == np.sign(e.effect) if e.effect else 1.0
    found = np.zeros_like(p, dtype=bool)
    for family in _families(endpoints, correction):
        found[:, family] = holm_rejects(p[:, family], alpha)
    return [float(v) for v in (found & (sign > 0)).mean(axis=0)]


@dataclass(frozen=True)
class SimulatedPower:
    seeds: tuple[int, ...]
    power: list[list[float]]
    """power[i][j]: endpoint i found with seeds[j] seeds a side."""
    needed: list[int | None]
    """Per endpoint, the fewest of `seeds` whose power reaches POWER (None: none does)."""


def simulated_power(
    endpoints: Sequence[Endpoint],
    alpha: float = ALPHA,
    correction: str = "holm-study",
    seeds: Sequence[int] = SIM_SEEDS,
    runs: int = SIM_RUNS,
    seed: int = SIM_SEED,
) -> SimulatedPower:
    """simulate_rule at every seed count of `seeds`, and the fewest that reach POWER."""
    by_n = [simulate_rule(endpoints, n, alpha, correction, runs, seed) for n in seeds]
    power = [[by_n[j][i] for j in range(len(seeds))] for i in range(len(endpoints))]
    needed = [
        next((n for n, p in zip(seeds, row, strict=True) if p >= POWER), None) for row in power
    ]
    return SimulatedPower(tuple(seeds), power, needed)
