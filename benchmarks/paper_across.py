"""docs/reproduction.md's section across envs: ROLAH against each other method over the
main study's envs at once, from report.json's `across_envs` (worker/rl/across_envs.py),
with the paper's difference averaged over the same envs beside it."""

from __future__ import annotations

from typing import Any

from benchmarks.paper_study import Study, md_table, paper_cell
from benchmarks.reproduction_report import PAPER
from worker.rl.across_envs import MIN_ENVS, MIN_SEEDS
from worker.rl.report import column_label
from worker.rl.stats import fmt_p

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
