"""Statistics for the reports: intervals, Welch's test, one-way ANOVA, Holm's correction.

Pure functions on floats (numpy and the standard library only; scipy is not a
dependency). Student's t distribution is computed from the regularized
incomplete beta function, evaluated with its continued fraction (modified
Lentz), so non-integer degrees of freedom (Welch-Satterthwaite) work too:

    P(|T| > t) = I_{df / (df + t^2)}(df / 2, 1 / 2)

- `mean_interval`: mean and a confidence interval over seeds, by Student's t
  (default) or, for n >= 5, a percentile bootstrap with a fixed seed; the
  result says which was used.
- `t_two_sided_p_many`: Student's two-sided p elementwise over arrays (simulations).
- `welch_test`: Welch's two-sample t test (unequal variances), two-sided, with
  the matching confidence interval of the difference of the means.
- `stratified_welch`: the mean over strata (envs) of each stratum's difference of
  means, with its Welch-Satterthwaite interval and test (one stratum: `welch_test`).
- `paired_test`: Student's paired t test over pairs (the same seed's two agents
  against the same herds), two-sided, with its interval.
- `one_way_anova`: do equal-sized groups' means differ (Fisher's F, from the same
  incomplete beta), and the random-effects spread of the true means.
- `holm`: Holm-Bonferroni adjusted p-values (family-wise error control under
  any dependence between the tests).
- `compare_methods`: a reference method (ROLAH in the reports) against every
  other method, per row (disturbance), Welch's test per pair, Holm over every
  test of the family passed in, each labelled "significant (p_adj = ...)",
  "not significant (p_adj = ...)" or "n = 1: not tested".

docs/evaluation.md ("Statistics") states the choices.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np

LEVEL = 0.95
ALPHA = 0.05
BOOTSTRAP_MIN_N = 5
"""The bootstrap is offered from this many seeds on; below, its percentile interval is far
too narrow (with 3 seeds there are only 10 distinct resample means)."""
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0

_EPS = 1e-15
_TINY = 1e-300
_MAX_ITER = 10_000


# -- Student's t --------------------------------------------------------------


def _beta_cf(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (Numerical Recipes' betacf, modified Lentz)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c = 1.0
    d = 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, _MAX_ITER + 1):
        m2 = 2 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + aa / c
            c = c if abs(c) > _TINY else _TINY
            h *= d * c
        if abs(d * c - 1.0) < _EPS:
            return h
    raise ArithmeticError(f"incomplete beta: no convergence for a={a}, b={b}, x={x}")


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), for a, b > 0 and 0 <= x <= 1."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"betainc: x must lie in [0, 1], got {x}")
    return _betainc(a, b, x, 1.0 - x)


def _betainc(a: float, b: float, x: float, y: float) -> float:
    """I_x(a, b) with y = 1 - x given by the caller (exact where x is close to 1)."""
    if a <= 0 or b <= 0:
        raise ValueError(f"betainc: a and b must be positive, got a={a}, b={b}")
    if x <= 0.0:
        return 0.0
    if y <= 0.0:
        return 1.0
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(y)
    )
    # the fraction converges fast for x below the mean; use the symmetry above it
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_cf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_cf(b, a, y) / b


def _check_df(df: float) -> None:
    if not df > 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}")


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with df degrees of freedom (df need not be an integer)."""
    _check_df(df)
    if math.isnan(t):
        raise ValueError("t is NaN")
    if math.isinf(t):
        return 0.0
    t2 = t * t
    return _betainc(df / 2.0, 0.5, df / (df + t2), t2 / (df + t2))


def _beta_cf_many(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """_beta_cf elementwise over arrays: every element iterates until all have converged
    (a converged element's factor stays 1 to within _EPS, so iterating on changes nothing)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0

    def guard(v: np.ndarray) -> np.ndarray:
        return np.where(np.abs(v) > _TINY, v, _TINY)

    c = np.ones_like(x)
    d = 1.0 / guard(1.0 - qab * x / qap)
    h = d.copy()
    for m in range(1, _MAX_ITER + 1):
        m2 = 2 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 / guard(1.0 + aa * d)
            c = guard(1.0 + aa / c)
            h *= d * c
        if np.all(np.abs(d * c - 1.0) < _EPS):
            return h
    raise ArithmeticError("incomplete beta: no convergence for some elements")


_lgamma = np.frompyfunc(math.lgamma, 1, 1)


def t_two_sided_p_many(t: np.ndarray, df: np.ndarray) -> np.ndarray:
    """t_two_sided_p elementwise over arrays of t and df (finite t, df > 0): the same
    incomplete beta I_{df / (df + t^2)}(df / 2, 1 / 2), for simulations of many tests."""
    t2 = np.square(np.asarray(t, dtype=np.float64))
    df = np.broadcast_to(np.asarray(df, dtype=np.float64), t2.shape)
    if not np.all(df > 0) or not np.all(np.isfinite(t2)):
        raise ValueError("t_two_sided_p_many needs finite t and positive df")
    x, y = df / (df + t2), t2 / (df + t2)
    a, b = df / 2.0, np.full_like(df, 0.5)
    with np.errstate(divide="ignore"):
        log_front = (
            _lgamma(a + b).astype(np.float64)
            - _lgamma(a).astype(np.float64)
            - math.lgamma(0.5)
            + a * np.log(x)
            + b * np.log(y)
        )
    front = np.exp(log_front)
    direct = x < (a + 1.0) / (a + b + 2.0)
    cf = _beta_cf_many(np.where(direct, a, b), np.where(direct, b, a), np.where(direct, x, y))
    p = np.where(direct, front * cf / a, 1.0 - front * cf / b)
    return np.asarray(np.clip(p, 0.0, 1.0))


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with df degrees of freedom."""
    tail = t_two_sided_p(t, df) / 2.0
    return 1.0 - tail if t > 0 else tail


@lru_cache(maxsize=1024)
def t_quantile(p: float, df: float) -> float:
    """The t with P(T <= t) = p (0 < p < 1): bisection on P(|T| >= t) = 2 (1 - p)."""
    _check_df(df)
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: p must lie in (0, 1), got {p}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    target = 2.0 * (1.0 - p)  # the two-sided tail beyond t, which falls as t grows
    lo, hi = 0.0, 1.0
    while t_two_sided_p(hi, df) > target:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-15 * hi:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if t_two_sided_p(mid, df) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# -- intervals ----------------------------------------------------------------


@dataclass(frozen=True)
class Interval:
    """A mean over seeds and its confidence interval (None bounds for a single seed)."""

    mean: float
    lower: float | None
    upper: float | None
    n: int
    level: float
    method: str
    """"student-t", "bootstrap" or "none" (n = 1: no spread over seeds to build one from)."""
    detail: str
    """The method in words, for tables and report.json."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _finite(values: Sequence[float] | np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("no values")
    if not np.all(np.isfinite(v)):
        raise ValueError("values must be finite")
    return v


def mean_interval(
    values: Sequence[float] | np.ndarray,
    level: float = LEVEL,
    method: str = "student-t",
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> Interval:
    """The mean of `values` (one per seed) and a `level` confidence interval for it.

    method "student-t": mean +- t_{(1+level)/2, n-1} s / sqrt(n), s the sample std (ddof 1).
    method "bootstrap": the percentile interval of the means of `resamples` resamples
    with replacement, drawn from numpy's default_rng(seed) (deterministic); only from
    BOOTSTRAP_MIN_N seeds on, below which Student's t is used and the result says so.
    One value: no interval (lower = upper = None, method "none").
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    if method not in ("student-t", "bootstrap"):
        raise ValueError(f"method must be 'student-t' or 'bootstrap', got {method!r}")
    v = _finite(values)
    n, mean = int(v.size), float(v.mean())
    if n == 1:
        return Interval(mean, None, None, 1, level, "none", "n = 1: no interval over seeds")
    pct = f"{level * 100:g} %"
    if method == "bootstrap" and n >= BOOTSTRAP_MIN_N:
        rng = np.random.default_rng(seed)
        means = v[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
        alpha = 1.0 - level
        lower, upper = np.quantile(means, [alpha / 2.0, 1.0 - alpha / 2.0])
        detail = f"{pct} percentile bootstrap over seeds ({resamples} resamples, seed {seed})"
        return Interval(mean, float(lower), float(upper), n, level, "bootstrap", detail)
    half = t_quantile((1.0 + level) / 2.0, n - 1) * float(v.std(ddof=1)) / math.sqrt(n)
    detail = f"{pct} Student t interval over seeds (df = n - 1)"
    if method == "bootstrap":
        detail += f"; n < {BOOTSTRAP_MIN_N}, so no bootstrap"
    return Interval(mean, mean - half, mean + half, n, level, "student-t", detail)


# -- tests ----------------------------------------------------------------------


@dataclass(frozen=True)
class WelchResult:
    """Welch's two-sample t test of mean(a) = mean(b), two-sided."""

    t: float
    df: float
    p: float
    diff: float
    """mean(a) - mean(b)."""
    n_a: int
    n_b: int
    lower: float
    upper: float
    """The `level` interval of the difference: diff -+ t_{df, (1 + level)/2} se."""
    level: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def welch_test(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, level: float = LEVEL
) -> WelchResult:
    """t = (mean a - mean b) / se with se^2 = s_a^2/n_a + s_b^2/n_b (ddof 1),
    Welch-Satterthwaite df = (v_a + v_b)^2 / (v_a^2/(n_a-1) + v_b^2/(n_b-1)) with v = s^2/n,
    p = P(|T_df| >= |t|), and the interval diff -+ t_{df, (1 + level)/2} se, which excludes
    0 exactly when p < 1 - level.

    Needs two values per side. Both samples without any spread: the test is degenerate;
    t = 0, p = 1 for equal means, t = +-inf, p = 0 otherwise, df = n_a + n_b - 2, and the
    interval is the difference alone.
    """
    x, y = _finite(a), _finite(b)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"welch_test needs two values per sample, got {x.size} and {y.size}")
    return stratified_welch([(x, y)], level)


def stratified_welch(
    strata: Sequence[tuple[Sequence[float] | np.ndarray, Sequence[float] | np.ndarray]],
    level: float = LEVEL,
) -> WelchResult:
    """The equal-weight mean over E strata (e.g. envs) of each stratum's difference of
    means, D = (1/E) sum_e (mean a_e - mean b_e), tested against D = 0, two-sided.

    The samples are independent; se^2 = (1/E^2) sum_e (v_ae + v_be) with v = s^2/n (ddof 1),
    t = D / se, and the Welch-Satterthwaite df of that linear combination,
    df = (sum v)^2 / sum (v^2 / (n - 1)) over all 2E samples; p = P(|T_df| >= |t|) and the
    interval D -+ t_{df, (1 + level)/2} se. With one stratum it is `welch_test`. n_a, n_b
    are the samples' total sizes. Needs two values in every sample; no spread anywhere is
    degenerate as in welch_test (df = sum (n - 1)).
    """
    if not strata:
        raise ValueError("stratified_welch needs one stratum or more")
    pairs = [(_finite(a), _finite(b)) for a, b in strata]
    if min(min(x.size, y.size) for x, y in pairs) < 2:
        raise ValueError("stratified_welch needs two values in every sample")
    e = len(pairs)
    diff = sum(float(x.mean() - y.mean()) for x, y in pairs) / e
    samples = [s for pair in pairs for s in pair]
    v = [float(s.var(ddof=1)) / s.size for s in samples]
    se2 = sum(v) / (e * e)
    na, nb = sum(int(x.size) for x, _ in pairs), sum(int(y.size) for _, y in pairs)
    if se2 == 0.0:
        t = 0.0 if diff == 0.0 else math.copysign(math.inf, diff)
        df0 = float(sum(s.size - 1 for s in samples))
        return WelchResult(t, df0, float(diff == 0.0), diff, na, nb, diff, diff, level)
    t = diff / math.sqrt(se2)
    df = sum(v) ** 2 / sum(vi * vi / (s.size - 1) for vi, s in zip(v, samples, strict=True))
    half = t_quantile((1.0 + level) / 2.0, df) * math.sqrt(se2)
    return WelchResult(t, df, t_two_sided_p(t, df), diff, na, nb, diff - half, diff + half, level)


def paired_test(
    a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray, level: float = LEVEL
) -> WelchResult:
    """Student's paired t test of mean(a - b) = 0 over pairs (a_i, b_i), two-sided: with
    d = a - b, t = mean d / (s_d / sqrt n) (ddof 1), df = n - 1, p = P(|T_df| >= |t|), and
    the interval mean d -+ t_{df, (1 + level)/2} s_d / sqrt n. Returned as a WelchResult
    with n_a = n_b = n (the fields mean the same).

    Needs two pairs of equal length. No spread in d: degenerate as in welch_test (t = 0,
    p = 1 for d all 0, else t = +-inf, p = 0; the interval is the difference alone).
    """
    x, y = _finite(a), _finite(b)
    if x.size != y.size or x.size < 2:
        raise ValueError(f"paired_test needs two pairs or more, got {x.size} and {y.size}")
    d = x - y
    n, diff = int(d.size), float(d.mean())
    se = math.sqrt(float(d.var(ddof=1)) / n)
    if se == 0.0:
        t = 0.0 if diff == 0.0 else math.copysign(math.inf, diff)
        return WelchResult(t, float(n - 1), float(diff == 0.0), diff, n, n, diff, diff, level)
    t = diff / se
    half = t_quantile((1.0 + level) / 2.0, n - 1) * se
    return WelchResult(
        t, float(n - 1), t_two_sided_p(t, n - 1), diff, n, n, diff - half, diff + half, level
    )


def f_sf(f: float, d1: float, d2: float) -> float:
    """P(F >= f) for Fisher's F with (d1, d2) degrees of freedom:
    I_{d2 / (d2 + d1 f)}(d2 / 2, d1 / 2)."""
    _check_df(d1)
    _check_df(d2)
    if math.isnan(f):
        raise ValueError("f is NaN")
    if f <= 0.0:
        return 1.0
    if math.isinf(f):
        return 0.0
    return _betainc(d2 / 2.0, d1 / 2.0, d2 / (d2 + d1 * f), d1 * f / (d2 + d1 * f))


@dataclass(frozen=True)
class AnovaResult:
    """One-way analysis of variance of groups of equal size n: do the group means differ?"""

    f: float
    df_between: int
    df_within: int
    p: float
    ms_between: float
    ms_within: float
    between_sd: float
    """The random-effects estimate of the standard deviation of the true group means,
    sqrt(max(0, ms_between - ms_within) / n): the spread left once the noise of each
    group's mean (ms_within / n) is taken out."""
    n: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def one_way_anova(groups: Sequence[Sequence[float]] | np.ndarray) -> AnovaResult:
    """F = ms_between / ms_within over a (groups, n) table, p = P(F_{g-1, g(n-1)} >= F).

    Needs two groups of two values each. No spread within any group: F is +inf (p 0)
    when the means differ, and 0 (p 1) when they do not.
    """
    x = np.asarray(groups, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] < 2:
        raise ValueError(f"one_way_anova needs a (groups >= 2, n >= 2) table, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("one_way_anova: the values must be finite")
    g, n = x.shape
    means = x.mean(axis=1)
    ms_between = float(n * ((means - x.mean()) ** 2).sum() / (g - 1))
    ms_within = float(((x - means[:, None]) ** 2).sum() / (g * (n - 1)))
    between_sd = math.sqrt(max(0.0, ms_between - ms_within) / n)
    d1, d2 = g - 1, g * (n - 1)
    degenerate = 0.0 if ms_between == 0.0 else math.inf  # no spread within any group
    f = ms_between / ms_within if ms_within > 0.0 else degenerate
    return AnovaResult(f, d1, d2, f_sf(f, d1, d2), ms_between, ms_within, between_sd, n)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the order given.

    Sorted ascending p_(1) <= ... <= p_(m): p_adj_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)).
    Rejecting where p_adj <= alpha controls the family-wise error rate at alpha.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.size and (np.any(np.isnan(p)) or np.any(p < 0) or np.any(p > 1)):
        raise ValueError("p-values must lie in [0, 1]")
    m = int(p.size)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * float(p[i])))
        adjusted[i] = running
    return [float(v) for v in adjusted]


def fmt_p(p: float) -> str:
    """0.012, 0.340, 1.000; below 0.001 in scientific notation (3.2e-05); a p that
    underflowed to 0 as "< 1e-300" (a double's smallest normal is about 2.2e-308)."""
    if p >= 0.001:
        return f"{p:.3f}"
    return f"{p:.1e}" if p > 0.0 else "< 1e-300"


@dataclass(frozen=True)
class Comparison:
    """The reference method against one other method on one row."""

    row: str
    reference: str
    method: str
    diff: float
    """mean(reference) - mean(method), over seeds."""
    diff_lower: float | None
    diff_upper: float | None
    """Welch's 95 % interval of `diff`, per test (not adjusted for the family); None where
    not tested."""
    n_reference: int
    n_method: int
    t: float | None
    df: float | None
    p: float | None
    p_adj: float | None
    """Holm-adjusted over the family (every test of the compare_methods call)."""
    significant: bool | None
    """p_adj <= alpha; None where not tested."""
    label: str
    family: int
    """How many tests the Holm correction ran over."""
    alpha: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def of(
        cls,
        where: tuple[str, str, str],
        diff: float,
        n: tuple[int, int],
        test: WelchResult | None,
        p_adj: float | None,
        family: int,
        alpha: float = ALPHA,
    ) -> Comparison:
        """A comparison of (row, reference, method) from its test (None: not tested, for
        want of 2 values a side) and its Holm-adjusted p, labelled."""
        significant = None if p_adj is None else p_adj <= alpha
        if p_adj is None:
            label = f"n = {min(n)}: not tested"
        else:
            label = f"{'' if significant else 'not '}significant (p_adj = {fmt_p(p_adj)})"
        row, reference, method = where
        return cls(
            row=row,
            reference=reference,
            method=method,
            diff=diff,
            diff_lower=None if test is None else test.lower,
            diff_upper=None if test is None else test.upper,
            n_reference=n[0],
            n_method=n[1],
            t=None if test is None else test.t,
            df=None if test is None else test.df,
            p=None if test is None else test.p,
            p_adj=p_adj,
            significant=significant,
            label=label,
            family=family,
            alpha=alpha,
        )


def compare_methods(
    cells: Mapping[str, Mapping[str, Sequence[float] | None]],
    reference: str,
    alpha: float = ALPHA,
) -> list[Comparison]:
    """Per row (e.g. a disturbance), `reference` against every other method of that row.

    cells: row -> method -> the per-seed values (None or empty: no cell, no comparison).
    Each pair is Welch's two-sided test of mean(reference) = mean(method); the Holm
    correction runs over every test in `cells` (pass one row to correct per row). A pair
    with fewer than 2 seeds on a side is not tested ("n = 1: not tested") and is not
    counted in the family. The result follows the order of `cells` and of its rows.
    """
    pending: list[tuple[str, str, np.ndarray, np.ndarray]] = []
    for row, by_method in cells.items():
        ref = by_method.get(reference)
        if ref is None or len(ref) == 0:
            continue
        for method, values in by_method.items():
            if method == reference or values is None or len(values) == 0:
                continue
            pending.append((row, method, _finite(ref), _finite(values)))
    tests = {
        (row, method): welch_test(a, b) for row, method, a, b in pending if min(a.size, b.size) >= 2
    }
    keys = list(tests)
    adjusted = dict(zip(keys, holm([tests[k].p for k in keys]), strict=True))
    out = []
    for row, method, a, b in pending:
        test = tests.get((row, method))
        p_adj = None if test is None else adjusted[(row, method)]
        diff, n = float(a.mean() - b.mean()), (int(a.size), int(b.size))
        out.append(Comparison.of((row, reference, method), diff, n, test, p_adj, len(keys), alpha))
    return out
