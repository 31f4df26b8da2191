"""worker/rl/stats.py: Student's t and Fisher's F against tables, Welch, Holm and the one-way
ANOVA by hand, interval coverage (of a mean and of Welch's difference), the ANOVA's p under
the null and its spread estimate by Monte Carlo, and compare_methods' labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worker.rl.stats import (
    betainc,
    compare_methods,
    f_sf,
    fmt_p,
    holm,
    mean_interval,
    one_way_anova,
    paired_test,
    t_cdf,
    t_quantile,
    t_two_sided_p,
    welch_test,
)


@pytest.mark.parametrize(
    ("p", "df", "expected"),
    [
        (0.975, 1, 12.706205),  # tables of Student's t
        (0.975, 2, 4.302653),
        (0.975, 9, 2.262157),
        (0.95, 5, 2.015048),
        (0.995, 30, 2.749996),
        (0.975, 1e7, 1.959964),  # the normal limit
    ],
)
def test_t_quantile_matches_the_tables(p: float, df: float, expected: float) -> None:
    assert t_quantile(p, df) == pytest.approx(expected, abs=2e-6)
    assert t_quantile(1 - p, df) == pytest.approx(-expected, abs=2e-6)
    assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-9)


def test_t_cdf_matches_closed_forms() -> None:
    assert t_cdf(0.0, 3.7) == 0.5
    for t in (-3.0, -0.5, 0.25, 1.0, 7.0):
        assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-13)  # Cauchy
        assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(t * t + 2)), abs=1e-13)
    assert t_cdf(2.0, 5) == pytest.approx(0.9490303, abs=1e-7)
    assert t_two_sided_p(math.inf, 3) == 0.0 and t_two_sided_p(0.0, 3) == 1.0


def test_t_cdf_with_a_non_integer_df_matches_the_integrated_density() -> None:
    df, t = 2.7, 1.3
    x = np.linspace(-t, t, 200_001)
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    pdf = np.exp(log_c - (df + 1) / 2 * np.log1p(x * x / df))
    inside = float(np.sum((pdf[1:] + pdf[:-1]) / 2 * np.diff(x)))
    assert t_two_sided_p(t, df) == pytest.approx(1 - inside, abs=1e-9)


def test_betainc_special_cases() -> None:
    for x in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert betainc(1, 1, x) == pytest.approx(x, abs=1e-14)
        assert betainc(3, 1, x) == pytest.approx(x**3, abs=1e-14)
    assert betainc(4.5, 4.5, 0.5) == pytest.approx(0.5, abs=1e-14)
    with pytest.raises(ValueError):
        betainc(1, 1, 1.5)


def test_welch_matches_a_hand_computation() -> None:
    # a: mean 2, s^2 1; b: mean 5.5, s^2 5/3. v_a = 1/3, v_b = 5/12, v_a + v_b = 3/4.
    r = welch_test([1, 2, 3], [4, 5, 6, 7])
    assert r.diff == -3.5 and (r.n_a, r.n_b) == (3, 4)
    assert r.t == pytest.approx(-3.5 / math.sqrt(0.75), abs=1e-12)  # -4.041452
    # df = (3/4)^2 / ((1/3)^2 / 2 + (5/12)^2 / 3) = 243 / 49
    assert r.df == pytest.approx(243 / 49, abs=1e-12)
    assert r.p == pytest.approx(t_two_sided_p(r.t, r.df)) and 0.0100 < r.p < 0.0102


def test_welch_with_equal_variances_has_the_pooled_df_and_the_tables_p() -> None:
    # s^2 = 1 both, n = 3 both: df = (2/3)^2 / (2 (1/3)^2 / 2) = 4, t = -1 / sqrt(2/3).
    r = welch_test([1, 2, 3], [2, 3, 4])
    assert r.df == pytest.approx(4.0) and r.t == pytest.approx(-1.224745, abs=1e-6)
    # Student's t with 4 df in closed form: F(t) = 1/2 + 3/8 u (1 - u^2/12), u = t/sqrt(1+t^2/4)
    u = abs(r.t) / math.sqrt(1 + r.t**2 / 4)
    assert r.p == pytest.approx(2 * (0.5 - 3 / 8 * u * (1 - u * u / 12)), abs=1e-12)  # 0.2879


def test_welch_degenerate_and_too_small_samples() -> None:
    assert welch_test([1, 1], [1, 1]).p == 1.0
    r = welch_test([2, 2, 2], [1, 1])
    assert r.p == 0.0 and r.t == math.inf
    with pytest.raises(ValueError, match="two values per sample"):
        welch_test([1.0], [1.0, 2.0])


def test_welchs_interval_is_the_set_of_differences_the_test_does_not_reject() -> None:
    a, b = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0, 7.0]
    r = welch_test(a, b)
    assert r.level == 0.95 and r.lower < r.diff < r.upper
    assert r.diff - r.lower == pytest.approx(r.upper - r.diff)
    # Testing mean(a) - mean(b) = d: Welch's test of (a - d) against b. At either end of
    # the interval its p is 0.05, inside it more, outside it less.
    for end in (r.lower, r.upper):
        assert welch_test(np.subtract(a, end), b).p == pytest.approx(0.05, abs=1e-9)
    assert welch_test(np.subtract(a, r.diff), b).p == pytest.approx(1.0)
    assert welch_test(np.subtract(a, r.upper + 0.1), b).p < 0.05
    wide = welch_test(a, b, level=0.99)
    assert wide.lower < r.lower and wide.upper > r.upper
    flat = welch_test([2, 2, 2], [1, 1])
    assert flat.lower == flat.upper == flat.diff == 1.0


@pytest.mark.parametrize(
    ("n_a", "n_b", "std_a", "std_b", "low", "high"),
    [
        (3, 4, 1.0, 3.0, 0.93, 0.97),
        (3, 3, 0.1, 0.1, 0.93, 0.98),
        # Welch's known shortfall with 2 runs on the spread-out side: about 0.92 here,
        # which docs/evaluation.md states.
        (2, 3, 0.3, 0.1, 0.90, 0.945),
    ],
)
def test_welchs_interval_covers_the_true_difference_at_about_its_level(
    n_a: int, n_b: int, std_a: float, std_b: float, low: float, high: float
) -> None:
    rng = np.random.default_rng(3)
    draws, true_diff = 4000, 0.3
    covered = 0
    for _ in range(draws):
        r = welch_test(rng.normal(1.0, std_a, n_a), rng.normal(0.7, std_b, n_b))
        covered += r.lower <= true_diff <= r.upper
    assert low <= covered / draws <= high


def test_paired_t_matches_a_hand_computation() -> None:
    # d = a - b = (1, 2, 6): mean 3, s_d^2 = (4 + 1 + 9) / 2 = 7, se = sqrt(7 / 3), df 2.
    r = paired_test([3, 5, 9], [2, 3, 3])
    assert (r.diff, r.df, r.n_a, r.n_b) == (3.0, 2.0, 3, 3)
    assert r.t == pytest.approx(3 / math.sqrt(7 / 3), abs=1e-12)  # 1.963961
    # Student's t with 2 df in closed form: P(|T| > t) = 1 - t / sqrt(2 + t^2)
    assert r.p == pytest.approx(1 - r.t / math.sqrt(2 + r.t**2), abs=1e-12)  # 0.1885
    half = 4.302653 * math.sqrt(7 / 3)  # t_{2, 0.975} from the tables
    assert (r.lower, r.upper) == (pytest.approx(3 - half, abs=1e-5), pytest.approx(3 + half))
    assert paired_test([3, 5, 9], [2, 3, 3]).p != welch_test([3, 5, 9], [2, 3, 3]).p


def test_pairing_takes_out_what_both_sides_share() -> None:
    """Each pair shares a large offset (a seed's herd strength): the paired test sees the
    constant +0.1 between them, Welch's two-sample test drowns it in the offsets."""
    shared = np.array([0.0, 0.5, -0.4, 0.9, -0.7])
    a = 1.0 + shared + np.array([0.11, 0.09, 0.10, 0.12, 0.08])
    b = 1.0 + shared
    assert paired_test(a, b).p < 1e-3 < 0.5 < welch_test(a, b).p
    assert paired_test([1, 1], [1, 1]).p == 1.0
    flat = paired_test([2, 3, 4], [1, 2, 3])
    assert flat.p == 0.0 and flat.t == math.inf and flat.lower == flat.upper == 1.0
    with pytest.raises(ValueError, match="two pairs"):
        paired_test([1.0, 2.0], [1.0, 2.0, 3.0])


def test_paired_t_rejects_at_its_level_and_its_interval_covers() -> None:
    """Monte Carlo at n = 3 pairs with a shared offset per pair: under the null the test
    rejects about 5 % of the time, and the interval covers the true difference about 95 %."""
    rng = np.random.default_rng(11)
    draws, rejected, covered = 20_000, 0, 0
    for _ in range(draws):
        shared = rng.normal(0.0, 1.0, 3)
        null = paired_test(shared + rng.normal(0, 0.2, 3), shared + rng.normal(0, 0.2, 3))
        rejected += null.p < 0.05
        shifted = paired_test(shared + 0.3 + rng.normal(0, 0.2, 3), shared + rng.normal(0, 0.2, 3))
        covered += shifted.lower <= 0.3 <= shifted.upper
    assert 0.044 <= rejected / draws <= 0.056  # 3 binomial sd of 0.0015 either side
    assert 0.944 <= covered / draws <= 0.956


def test_holm_matches_a_hand_computation() -> None:
    # sorted: 0.005 x 4 = 0.02, 0.01 x 3 = 0.03, 0.03 x 2 = 0.06, 0.04 x 1 = 0.04 -> 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.01, 0.02, 0.03]) == pytest.approx([0.03, 0.04, 0.04])
    assert holm([0.5, 0.6]) == [1.0, 1.0]
    assert holm([0.2]) == [0.2] and holm([]) == []


def test_student_t_interval_covers_the_true_mean_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(12)
    draws, n, mu = 4000, 3, 1.5
    samples = rng.normal(mu, 2.0, size=(draws, n))
    covered = 0
    for s in samples:
        iv = mean_interval(s)
        assert iv.lower is not None and iv.upper is not None
        covered += iv.lower <= mu <= iv.upper
    assert 0.93 <= covered / draws <= 0.97


def test_mean_interval_by_hand_and_its_methods() -> None:
    iv = mean_interval([1.0, 2.0, 3.0])  # s = 1: 2 +- 4.302653 / sqrt(3)
    assert iv.method == "student-t" and iv.n == 3 and iv.level == 0.95
    assert iv.lower == pytest.approx(2 - 4.302653 / math.sqrt(3), abs=1e-6)
    assert iv.upper == pytest.approx(2 + 4.302653 / math.sqrt(3), abs=1e-6)
    one = mean_interval([0.7])
    assert (one.mean, one.lower, one.upper, one.method) == (0.7, None, None, "none")
    few = mean_interval([1.0, 2.0, 3.0], method="bootstrap")  # too few seeds for it
    assert few.method == "student-t" and "no bootstrap" in few.detail
    values = np.random.default_rng(3).normal(0.0, 1.0, size=8)
    boot = mean_interval(values, method="bootstrap")
    assert boot.method == "bootstrap" and "seed 0" in boot.detail
    assert boot == mean_interval(values, method="bootstrap")  # a fixed seed: reproducible
    assert boot.lower is not None and boot.upper is not None
    assert boot.lower < float(np.mean(values)) < boot.upper
    with pytest.raises(ValueError):
        mean_interval([1.0, 2.0], method="wald")


def test_compare_methods_labels_same_and_separated_samples() -> None:
    cells: dict[str, dict[str, list[float] | None]] = {
        # two draws of n = 3 from one distribution (normal, mean 0.5, std 0.04)
        "none": {"rolah": [0.48, 0.55, 0.51], "rarl": [0.53, 0.46, 0.52]},
        "worst_adversary": {"rolah": [0.80, 0.82, 0.81], "rarl": [0.20, 0.21, 0.19]},
        "action_noise": {"rolah": [0.6], "rarl": [0.5, 0.4], "rap": None},
    }
    out = {(c.row, c.method): c for c in compare_methods(cells, "rolah")}
    assert set(out) == {("none", "rarl"), ("worst_adversary", "rarl"), ("action_noise", "rarl")}
    alike, apart = out[("none", "rarl")], out[("worst_adversary", "rarl")]
    assert alike.label.startswith("not significant (p_adj = ") and alike.significant is False
    assert apart.label.startswith("significant (p_adj = ") and apart.significant is True
    assert apart.diff == pytest.approx(0.61) and apart.reference == "rolah"
    assert alike.family == apart.family == 2  # the untested pair is not in the family
    assert alike.p is not None and apart.p is not None and apart.p_adj is not None
    assert [alike.p_adj, apart.p_adj] == pytest.approx(holm([alike.p, apart.p]))
    assert apart.label == f"significant (p_adj = {fmt_p(apart.p_adj)})"
    welch = welch_test([0.80, 0.82, 0.81], [0.20, 0.21, 0.19])
    assert (apart.diff_lower, apart.diff_upper) == (welch.lower, welch.upper)
    assert alike.diff_lower is not None and alike.diff_upper is not None
    assert alike.diff_lower < 0 < alike.diff_upper  # not significant: 0 is inside
    untested = out[("action_noise", "rarl")]
    assert untested.label == "n = 1: not tested" and untested.p is None and untested.t is None
    assert untested.diff_lower is None and untested.diff_upper is None


def test_compare_methods_rarely_calls_samples_of_one_distribution_significant() -> None:
    """One test per family: the rate of "significant" is Welch's size, at most about 5 %."""
    rng = np.random.default_rng(7)
    draws = rng.normal(0.5, 0.1, size=(2000, 2, 3))
    hits = sum(
        compare_methods({"none": {"rolah": list(a), "rarl": list(b)}}, "rolah")[0].significant
        is True
        for a, b in draws
    )
    assert hits / len(draws) <= 0.065


def test_fmt_p() -> None:
    assert fmt_p(0.0123) == "0.012" and fmt_p(1.0) == "1.000" and fmt_p(3.2e-5) == "3.2e-05"
    assert fmt_p(0.0) == "< 1e-300" and fmt_p(5e-324) == "4.9e-324"  # underflow, subnormal


# -- one-way ANOVA --------------------------------------------------------------


@pytest.mark.parametrize(
    ("f", "d1", "d2", "expected"),
    [
        (4.10, 2, 10, 0.05),  # the F table's 5 % points
        (2.87, 4, 20, 0.05),
        (4.94, 3, 20, 0.01),  # and its 1 % point
        (1.0, 1, 1, 0.5),  # F(1, 1) is symmetric about 1 in log
    ],
)
def test_f_sf_matches_the_tables(f: float, d1: float, d2: float, expected: float) -> None:
    assert f_sf(f, d1, d2) == pytest.approx(expected, abs=2e-3)


def test_f_sf_of_one_numerator_df_is_the_two_sided_t() -> None:
    # F(1, d) is T_d squared
    for t, df in ((1.3, 4.0), (2.5, 17.0), (0.2, 60.0)):
        assert f_sf(t * t, 1, df) == pytest.approx(t_two_sided_p(t, df), rel=1e-10)


def test_anova_matches_a_hand_computation() -> None:
    groups = [[1.0, 2.0, 3.0], [2.0, 3.0, 4.0], [6.0, 7.0, 8.0]]
    r = one_way_anova(groups)
    # means 2, 3, 7 around 4: ms_between = 3 * (4 + 1 + 9) / 2 = 21; ms_within = 6 / 6 = 1
    assert (r.ms_between, r.ms_within, r.f) == pytest.approx((21.0, 1.0, 21.0))
    assert (r.df_between, r.df_within, r.n) == (2, 6, 3)
    assert r.between_sd == pytest.approx(math.sqrt(20.0 / 3.0))
    assert r.p == pytest.approx(f_sf(21.0, 2, 6))
    assert 0.001 < r.p < 0.005  # the 1 % point of F(2, 6) is 10.9, the 0.1 % one 27.0


def test_anova_degenerate_and_too_small_tables() -> None:
    assert one_way_anova([[1.0, 1.0], [1.0, 1.0]]).p == 1.0
    same_within = one_way_anova([[1.0, 1.0], [2.0, 2.0]])
    assert same_within.f == math.inf and same_within.p == 0.0
    for bad in ([[1.0, 2.0]], [[1.0], [2.0]], [[1.0, math.nan], [2.0, 3.0]]):
        with pytest.raises(ValueError):
            one_way_anova(bad)


def test_anova_p_is_uniform_when_the_groups_share_a_mean() -> None:
    rng = np.random.default_rng(3)
    p = np.array([one_way_anova(rng.normal(5.0, 2.0, (10, 8))).p for _ in range(2000)])
    assert abs(float(np.mean(p < 0.05)) - 0.05) < 0.015
    assert abs(float(np.mean(p < 0.5)) - 0.5) < 0.04


def test_anova_between_sd_estimates_the_spread_of_the_true_means() -> None:
    # Monte Carlo: 10 groups whose true means have sd 1.5, each seen through 20 draws of sd 4
    rng = np.random.default_rng(4)
    variances = []
    for _ in range(2000):
        means = rng.normal(0.0, 1.5, 10)
        table = means[:, None] + rng.normal(0.0, 4.0, (10, 20))
        r = one_way_anova(table)
        variances.append((r.ms_between - r.ms_within) / r.n)  # unbiased before the clip
    assert float(np.mean(variances)) == pytest.approx(1.5**2, rel=0.08)
