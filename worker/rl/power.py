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
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from worker.rl.stats import ALPHA, t_quantile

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
