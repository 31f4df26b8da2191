"""Held-out herds: ROLAH's agents and another method's, on the herds neither trained against.

A cross-validation step (worker/rl/study/local.py) scores an agent against the worst
member of another method's herd of the same env and seed. The cross table's diagonal
favours each method by construction (its agents trained against those very herds), and
its rows compare the agents on one herd at a time. This test takes, for ROLAH and another
method X, the herds of the methods other than both (the held-out herds): at each seed,
each agent's score is its lowest cross-validation return over them (the strongest push it
met among herds it never trained against), and the test is Student's paired t over seeds
of ROLAH's score minus X's (stats.paired_test). Both agents of a seed faced the very same
herd members, so pairing takes the herds' strength, which varies from seed to seed, out
of the difference. Holm over the tests of one env.

The set is the same for both agents of a pair and for every seed of it: a held-out herd
method without a cross-validation of both agents at some seed the pair shares is left out
of the pair's set (rather than that seed). The test was added after the cross table was
read: an exploratory comparison, a family of its own, not one of Table 1's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worker.rl.power import POWER, detectable_difference
from worker.rl.report import METHOD_LABELS, column_order
from worker.rl.stats import ALPHA, Comparison, WelchResult, fmt_p, holm, paired_test

REFERENCE = "rolah"
ROW = "heldout_herds"
PLAN_SEEDS = 10
"""The seed count the planning figures also size the test for: the paper's."""

Scores = dict[str, dict[int, dict[str, float]]]
"""agent method -> seed -> herd method -> normalized return against that herd's worst."""


def cross_scores(crosses: list[dict[str, Any]], env: str) -> Scores:
    """The normalized cross-validation returns of one env (TRPO agents, as Table 1's)."""
    out: Scores = {}
    for r in crosses:
        herd = r["disturbances"]["cross_herd"]
        if r["env_id"] != env or r.get("optimizer", "trpo") != "trpo":
            continue
        if herd.get("normalized_mean") is None:
            continue
        seeds = out.setdefault(r["method"], {})
        seeds.setdefault(int(r["train_seed"]), {})[herd["source_method"]] = float(
            herd["normalized_mean"]
        )
    return out


def pair_plan(scores: Scores, method: str) -> tuple[list[int], list[str]] | None:
    """The seeds and held-out herd methods of ROLAH against `method`; None if none."""
    ours, theirs = scores.get(REFERENCE, {}), scores.get(method, {})
    herds = {h for by_seed in scores.values() for met in by_seed.values() for h in met}
    candidates = column_order(herds - {REFERENCE, method})
    seeds = sorted(
        s
        for s in set(ours) & set(theirs)
        if any(h in ours[s] and h in theirs[s] for h in candidates)
    )
    held = [h for h in candidates if all(h in ours[s] and h in theirs[s] for s in seeds)]
    return (seeds, held) if seeds and held else None


def worst_over(scores: Scores, method: str, seeds: list[int], herds: list[str]) -> list[float]:
    return [min(scores[method][s][h] for h in herds) for s in seeds]


def heldout_tests(crosses: list[dict[str, Any]]) -> dict[str, Any]:
    """ROLAH against every other agent method on their held-out herds, per env."""
    tests: list[dict[str, Any]] = []
    for env in sorted({r["env_id"] for r in crosses}):
        scores = cross_scores(crosses, env)
        planned = []
        for method in column_order(set(scores) - {REFERENCE}):
            plan = pair_plan(scores, method)
            if plan is not None:
                seeds, herds = plan
                a, b = (worst_over(scores, m, seeds, herds) for m in (REFERENCE, method))
                planned.append((method, seeds, herds, a, b))
        results = [paired_test(a, b) if len(a) >= 2 else None for *_, a, b in planned]
        ps = [t.p for t in results if t is not None]
        adjusted = iter(holm(ps)) if ps else iter(())
        for (method, seeds, herds, a, b), t in zip(planned, results, strict=True):
            tests.append(_test(env, method, seeds, herds, a, b, t, next(adjusted, None), len(ps)))
    return {
        "reference": REFERENCE,
        "difference": "ROLAH's lowest return over the held-out herds minus the other's",
        "test": "Student's paired t test over seeds (stats.paired_test), two-sided",
        "correction": "Holm-Bonferroni over the tests of one env (family-wise error 0.05)",
        "alpha": ALPHA,
        "tests": tests,
    }


def _test(
    env: str,
    method: str,
    seeds: list[int],
    herds: list[str],
    a: list[float],
    b: list[float],
    t: WelchResult | None,
    p_adj: float | None,
    family: int,
) -> dict[str, Any]:
    diff = t.diff if t is not None else a[0] - b[0]  # untested: one pair
    where = (ROW, REFERENCE, method)
    comparison = Comparison.of(where, diff, (len(a), len(b)), t, p_adj, family)
    names = ", ".join(METHOD_LABELS.get(h, h).split(" (")[0] for h in herds)
    return {
        "env_id": env,
        "row_label": f"worst of the held-out herds ({names})",
        "herds": herds,
        "seeds": seeds,
        "values": {REFERENCE: a, method: b},
        **comparison.to_dict(),
        **planning(a, b),
    }


def planning(a: list[float], b: list[float]) -> dict[str, float | None]:
    """The paired test's planning figures (worker/rl/power.py, paired): sd_diff, the spread
    of the per-seed differences (ddof 1), and the true difference the test at 5 % finds 80 %
    of the time with these seeds (detectable_diff) and with PLAN_SEEDS pairs; None where
    one pair, or no spread, leaves nothing to plan from."""
    d = np.subtract(a, b)
    sd = float(d.std(ddof=1)) if d.size >= 2 else 0.0
    if not sd > 0.0:
        return {"sd_diff": None, "detectable_diff": None, f"detectable_diff_{PLAN_SEEDS}": None}
    return {
        "sd_diff": sd,
        "detectable_diff": detectable_difference(sd, int(d.size), paired=True),
        f"detectable_diff_{PLAN_SEEDS}": detectable_difference(sd, PLAN_SEEDS, paired=True),
    }


HELDOUT_NOTE = (
    "At each seed, each agent's lowest return over the herds of the methods other than "
    "both (the held-out herds, the same for both agents); Student's paired t over seeds of "
    "ROLAH's minus the other's, Holm over this env's tests. A herd method missing at a seed "
    "the pair shares is left out of its set. Exploratory: added after the cross table was "
    "read, a family of its own (worker/rl/study/heldout.py)."
)


def _plan_text(test: dict[str, Any]) -> str:
    """The planning figures of one test, where it has them (see `planning`)."""
    found, found_10 = test.get("detectable_diff"), test.get(f"detectable_diff_{PLAN_SEEDS}")
    if found is None or found_10 is None:
        return ""
    return (
        f"; sd of the differences {test['sd_diff']:.3f}, the test finds {found:.3f} "
        f"{round(POWER * 100)} % of "
        f"the time with these seeds, {found_10:.3f} with {PLAN_SEEDS}"
    )


def heldout_markdown(heldout: dict[str, Any]) -> list[str]:
    """One line per test: the herds, the two agents' mean scores, the paired difference."""
    lines = []
    for c in heldout["tests"]:
        env = c["env_id"].removesuffix("-v5")
        a, b = (c["values"][m] for m in (REFERENCE, c["method"]))
        means = f"{sum(a) / len(a):.3f} against {sum(b) / len(b):.3f}"
        diff = f"{c['diff']:+.3f}"
        if c["diff_lower"] is not None:
            diff += f" [{c['diff_lower']:+.3f}, {c['diff_upper']:+.3f}]"
            diff += f" (t = {c['t']:.2f}, df = {c['df']:.0f}, p = {fmt_p(c['p'])}; {c['label']})"
        else:
            diff += f" ({c['label']})"
        seeds = ", ".join(map(str, c["seeds"]))
        other = METHOD_LABELS.get(c["method"], c["method"])
        lines.append(
            f"- {env}, {c['row_label']}, seeds {seeds}: ROLAH {means} for {other}; "
            f"ROLAH minus {other} {diff}" + _plan_text(c)
        )
    return lines or ["No pair of agents met a herd that neither trained against."]
