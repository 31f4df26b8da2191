"""docs/reproduction.md's tests over the main study's envs at once: its primary endpoints
(the spec's report.primary, from worst-case.json: `primary_endpoints`), and the section
across envs, ROLAH against each other method from report.json's `across_envs`
(worker/rl/across_envs.py), exploratory, with the paper's difference averaged over the
same envs beside it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.paper_study import (
    WORST_CASE,
    Study,
    WorstCase,
    md_table,
    paper_cell,
    paper_retention,
)
from benchmarks.reproduction_report import PAPER
from worker.rl.across_envs import MIN_ENVS, MIN_SEEDS
from worker.rl.power import SIM_RUNS, SIM_SEED, simulated_power
from worker.rl.power import Endpoint as PowerEndpoint
from worker.rl.report import column_label
from worker.rl.stats import WelchResult, fmt_p, holm, welch_test
from worker.rl.study.spec import PrimaryEndpoints

NOTE = (
    "One test per disturbance and method over the envs at once (report.json's "
    "across_envs, worker/rl/across_envs.py): {definition} ({family} tests, family-wise "
    "error 0.05, a family of its own beside each env's). The estimate is the mean over the "
    "envs listed with it, so it changes meaning as envs enter. Envs: env (seeds of ROLAH, "
    "of the other). The paper's difference is the mean over the same envs of its Table 1's "
    "ROLAH minus the other method, in its own normalization (see Normalization); - where "
    "it lacks one of them."
)


def _envs(parts: list[dict[str, Any]]) -> str:
    return ", ".join(
        f"{p['env_id'].removesuffix('-v5')} ({p['n_reference']}, {p['n_method']})" for p in parts
    )


def paper_mean_difference(test: dict[str, Any]) -> float | None:
    """The paper's ROLAH minus the other method, averaged over the envs of `test`."""
    diffs = []
    for part in test["envs"]:
        cells = PAPER.get(part["env_id"], {}).get(test["row"], {})
        ours, other = cells.get(test["reference"]), cells.get(test["method"])
        if ours is None or other is None:
            return None
        diffs.append(ours[0] - other[0])
    return sum(diffs) / len(diffs) if diffs else None


def _verdict(test: dict[str, Any]) -> str:
    if test["p_adj"] is None:
        return f"not tested ({len(test['envs'])} env(s) with {MIN_SEEDS} seeds a side)"
    return "significant" if test["p_adj"] <= test["alpha"] else "not significant"


def _row(t: dict[str, Any]) -> list[str]:
    tested = t["p"] is not None
    return [
        t["row_label"],
        column_label(t["method"]),
        _envs(t["envs"]) or "-",
        "-" if t["diff"] is None else f"{t['diff']:+.3f}",
        f"[{t['diff_lower']:+.3f}, {t['diff_upper']:+.3f}]" if tested else "-",
        f"{t['df']:.1f}" if tested else "-",
        paper_cell(paper_mean_difference(t), t),
        fmt_p(t["p"]) if tested else "-",
        "-" if t["p_adj"] is None else fmt_p(t["p_adj"]),
        _verdict(t),
        _envs(t["left_out"]) or "-",
    ]


def across_section(study: Study) -> list[str]:
    """The section, or nothing where the study's report has no across_envs (one env)."""
    across = (study.report or {}).get("across_envs")
    if not across:
        return []
    tests = across["tests"]
    family = max((t["family"] for t in tests), default=0)
    out = ["## Across envs: ROLAH against each other method", ""]
    if family == 0:
        ready = dict.fromkeys(p["env_id"] for t in tests for p in t["envs"])
        return [
            *out,
            f"No test yet: a test needs {MIN_ENVS} envs where both methods have {MIN_SEEDS} "
            "seeds or more, and only "
            + (", ".join(ready) or "no env")
            + " has them so far (its own tests are in its section above; the test is "
            "described in worker/rl/across_envs.py).",
            "",
        ]
    head = ["disturbance", "ROLAH minus", "envs", "difference", "95 % interval", "df"]
    head += ["paper's difference", "p", "p_adj", "verdict", "left out (too few seeds)"]
    note = NOTE.format(definition=across["definition"], family=family)
    return [*out, note, "", *md_table(head, [_row(t) for t in tests]), ""]


# -- the primary endpoints ----------------------------------------------------------------


@dataclass
class Arm:
    """One method's agents of one env on the primary measure: their values (None: pending,
    `why` says what is missing) and how many of them are replacement agents."""

    values: list[float] | None
    why: str = ""
    replacements: int = 0
    lost: tuple[int, ...] = ()
    """Seeds whose agent has no checkpoint left (worst-case.json: "lost"), left out."""


def worst_case_arm(study: Study, agents: WorstCase | None, env: str, method: str) -> Arm:
    """The worst-case retention of each agent of Table 1 (each evaluated seed); pending
    while worst-case.json is absent or any of those agents is missing or incomplete there,
    never another measure in its place."""
    seeds = sorted(
        {int(r["train_seed"]) for r in study.evals if (r["env_id"], r["method"]) == (env, method)}
    )
    if not seeds:
        return Arm(None, "no evaluated agent")
    if agents is None:
        return Arm(None, "worst-case.json not computed yet")
    found = {s: agents.get((env, method, s)) for s in seeds}
    lost = tuple(s for s, a in found.items() if a is not None and a["agent_status"] == "lost")
    found = {s: a for s, a in found.items() if s not in lost}
    missing = [s for s, a in found.items() if a is None or not a.get("complete")]
    if missing:
        return Arm(
            None,
            f"seed{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} not complete",
        )
    complete = [a for a in found.values() if a is not None]
    replaced = sum(a["agent_status"] == "replacement" for a in complete)
    return Arm([float(a["retention"]) for a in complete], "", replaced, lost)


@dataclass
class Endpoint:
    env: str
    method: str
    reference: Arm
    other: Arm
    test: WelchResult | None = None
    p_adj: float | None = None
    family: int = 0

    @property
    def status(self) -> str:
        if self.reference.values is None or self.other.values is None:
            return "pending"
        return "tested" if self.test is not None else "not tested"


def primary_endpoints(
    study: Study, declared: PrimaryEndpoints, agents: WorstCase | None
) -> list[Endpoint]:
    """Every declared endpoint: Welch's test where both arms have 2 agents or more, Holm over
    each family of `declared.correction`; a pending or untested endpoint stays in its family
    at p = 1 (so an adjusted p never counts on an endpoint not yet in)."""
    ref = declared.reference
    out = []
    for env, m in declared.family():
        e = Endpoint(
            env, m, worst_case_arm(study, agents, env, ref), worst_case_arm(study, agents, env, m)
        )
        a, b = e.reference.values, e.other.values
        if a is not None and b is not None and min(len(a), len(b)) >= 2:
            e.test = welch_test(a, b)
        out.append(e)
    groups = (
        [out]
        if declared.correction == "holm-study"
        else [[e for e in out if e.env == env] for env in declared.envs]
    )
    for group in groups:
        adjusted = holm([1.0 if e.test is None else e.test.p for e in group])
        for e, q in zip(group, adjusted, strict=True):
            e.p_adj, e.family = (q if e.test is not None else None), len(group)
    return out


def _arm_cell(arm: Arm) -> str:
    if arm.values is None:
        return f"pending ({arm.why})"
    v = arm.values
    text = f"{sum(v) / len(v):.3f} (n={len(v)})" if v else "none"
    text += f", {arm.replacements} replacement agent(s)" if arm.replacements else ""
    if arm.lost:
        text += f"; seed{'s' if len(arm.lost) > 1 else ''} {', '.join(map(str, arm.lost))} lost"
    return text


def paper_gap(env: str, reference: str, method: str) -> float | None:
    """The paper's retention against its worst adversary, ROLAH's minus the other's."""
    a = paper_retention(env, "worst_adversary", reference)
    b = paper_retention(env, "worst_adversary", method)
    return None if a is None or b is None else a - b


def _endpoint_row(e: Endpoint, reference: str, alpha: float) -> list[str]:
    gap = paper_gap(e.env, reference, e.method)
    t = e.test
    if e.status == "pending":
        verdict = "pending"
    elif t is None:
        verdict = "not tested (n < 2 on a side)"
    else:
        verdict = "significant" if e.p_adj is not None and e.p_adj <= alpha else "not significant"
    return [
        e.env,
        column_label(e.method),
        _arm_cell(e.reference),
        _arm_cell(e.other),
        "-" if t is None else f"{t.diff:+.3f} [{t.lower:+.3f}, {t.upper:+.3f}]",
        "-" if gap is None else f"{gap:+.2f}",
        "-" if t is None else fmt_p(t.p),
        "-" if e.p_adj is None else fmt_p(e.p_adj),
        verdict,
    ]


PRIMARY_NOTE = (
    "Declared in {spec} (`report.primary`) before the worst case was computed: per env, "
    "ROLAH's retention against its worst case minus each other method's, where an agent's "
    "worst case is the lowest return of every adversary tried against it (Table 1's fresh "
    "attackers, attackers warm-started from herd members, every member of every herd of "
    "the study; {source}) and its retention that return over its own undisturbed mean. "
    "Welch's two-sided test over seeds, Holm over {family} at family-wise error {alpha:g}; "
    "a pending or untested endpoint counts as p = 1 in the family. The interval is the "
    "difference's 95 % Welch interval, per test. The paper's gap is its Table 1's retention "
    "against its worst adversary (that row over its undisturbed row), ROLAH's minus the "
    "other's: scale-free, so beside ours without a normalization question, though its "
    "adversary is not ours. Every other test on this page is exploratory."
)
WORST_CASE_LINK = (
    " Each agent's worst case, what reached it and the full agent x herd matrices: "
    "[reproduction/worst-case.md](reproduction/worst-case.md)."
)


def primary_section(
    study: Study, declared: PrimaryEndpoints | None, spec_name: str, agents: WorstCase | None
) -> list[str]:
    """The primary endpoints' table and the power of their rule, or why there are none."""
    out = ["## Primary endpoints: retention against the worst case", ""]
    if declared is None:
        return [*out, "None declared: every test on this page is exploratory.", ""]
    tests = primary_endpoints(study, declared, agents)
    family = (
        f"the study's {len(tests)} endpoints"
        if declared.correction == "holm-study"
        else "each env's endpoints"
    )
    source = f"docs/reproduction/{WORST_CASE.as_posix()}"
    source += "" if agents is not None else ", not there yet: every endpoint is pending"
    note = PRIMARY_NOTE.format(spec=spec_name, source=source, family=family, alpha=declared.alpha)
    note += WORST_CASE_LINK if agents is not None else ""
    head = ["env", "ROLAH minus", "ROLAH", "other", "difference [95 % interval]"]
    head += ["paper's gap", "p", "p_adj", "verdict"]
    rows = [_endpoint_row(e, declared.reference, declared.alpha) for e in tests]
    return [*out, note, "", *md_table(head, rows), "", *power_section(study, declared, tests)]


def _sd(values: list[float] | None) -> float | None:
    if values is None or len(values) < 2:
        return None
    sd = float(np.std(values, ddof=1))
    return sd if sd > 0.0 else None


def standin_sd(study: Study, env: str, method: str) -> float | None:
    """The largest spread over seeds of any retention in the report's Table 1 and cross
    tables for this env and method (a stand-in until the worst case lands)."""
    report = study.report or {}
    tables = [report.get("table"), (report.get("cross_validation") or {}).get("table")]
    sds = [
        cell["retention"]["std"]
        for table in tables
        for row in (table or {}).get("rows", [])
        if row["env_id"] == env
        for cell in [row["cells"].get(method)]
        if cell and cell.get("retention") and cell["retention"].get("std")
    ]
    return max(sds) if sds else None


SHOWN_SEEDS = (3, 5, 10, 20)


def power_section(study: Study, declared: PrimaryEndpoints, tests: list[Endpoint]) -> list[str]:
    """The simulated power of the primary rule (worker/rl/power.py, simulated_power) at the
    worst case's spreads, else at the stand-in spreads (said so), the paper's gaps true."""
    sds, standin = [], False
    for e in tests:
        a, b = _sd(e.reference.values), _sd(e.other.values)
        standin = standin or a is None or b is None
        a = a if a is not None else standin_sd(study, e.env, declared.reference)
        b = b if b is not None else standin_sd(study, e.env, e.method)
        sds.append((a, b))
    out = ["### How many seeds the primary rule needs", ""]
    endpoints = [
        PowerEndpoint(e.env, e.method, paper_gap(e.env, declared.reference, e.method) or 0.0, a, b)
        if a is not None and b is not None
        else PowerEndpoint(e.env, e.method, 0.0, 1.0, 1.0)  # no spread: a null member
        for e, (a, b) in zip(tests, sds, strict=True)
    ]
    unknown = {i for i, (a, b) in enumerate(sds) if a is None or b is None}
    sim = simulated_power(endpoints, declared.alpha, declared.correction)
    head = ["env", "ROLAH minus", "true gap (the paper's)", "sd (ROLAH, other)"]
    head += [f"found with {n}" for n in SHOWN_SEEDS] + ["seeds for 80 %"]
    rows = []
    for i, (p, row, first) in enumerate(zip(endpoints, sim.power, sim.needed, strict=True)):
        at = [row[sim.seeds.index(n)] for n in SHOWN_SEEDS]
        if i in unknown:
            no = "no spread over seeds yet: a null member of the family"
            rows.append([p.group, column_label(p.method), no, "-", *("-" for _ in at), "-"])
            continue
        rows.append(
            [
                p.group,
                column_label(p.method),
                f"{p.effect:+.2f}" if p.effect else "0 (no paper gap)",
            ]
            + [f"{p.sd_reference:.3f}, {p.sd_method:.3f}"]
            + [f"{v:.2f}" for v in at]
            + ["> 20" if first is None else str(first)]
        )
    spreads = "the spreads over seeds of the worst-case retention above" + (
        "; where an arm has fewer than 2 seeds there, a stand-in: per env and method the "
        "largest spread over seeds of any retention in Table 1 and the cross-validation below"
        if standin
        else ""
    )
    note = POWER_NOTE.format(runs=SIM_RUNS, seed=SIM_SEED, spreads=spreads)
    return [*out, note, "", *md_table(head, rows), ""]


POWER_NOTE = (
    "The chance that the rule above (Welch per endpoint, Holm over the declared family, "
    "ROLAH's seeds shared by its env's endpoints) finds each endpoint with n seeds a side, "
    "in {runs} simulated studies per n (worker/rl/power.py, simulated_power; fixed seed "
    "{seed}, so about ±0.013 near 0.8): normal per-seed retention at {spreads}, the true "
    "gaps the paper's (an endpoint the paper has no gap for: none, a null member of the "
    "family). Found: significant after Holm, in the gap's direction. Seeds for 80 %: the "
    "fewest of 2-20 reaching it. An sd from a few seeds is itself uncertain: a guide to "
    "the order of the cost."
)
