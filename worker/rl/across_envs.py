"""ROLAH against each other method across envs: the benchmark-level comparison.

Per row of Table 1 (a disturbance) and per other method, the estimate is the mean over
envs, each weighted equally, of the env's difference of means (ROLAH minus the other
method, normalized return), tested with `stats.stratified_welch`: the envs' seeds are
independent samples, the standard error sums every sample's s^2/n, and the df are the
Welch-Satterthwaite df of that sum. An env enters a test only where both methods have two
seeds or more there (else it is listed as left out, with its n); a test needs two envs
(one env is that env's own test in the report's comparisons). Holm's correction runs over
every test made here, a family of its own beside the per-env families.

The estimand is the mean over the envs that enter, so a test's envs are part of its
result. Pure: reads the report's table (worker/rl/report.py build_table), writes nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worker.rl.stats import ALPHA, WelchResult, fmt_p, holm, stratified_welch

MIN_SEEDS = 2
"""Seeds a side an env needs to enter a test (a sample's variance needs two)."""
MIN_ENVS = 2
"""Envs a test needs; with one it would repeat that env's own test."""
DEFINITION = (
    "the mean over envs (equal weights) of each env's difference of mean normalized "
    "returns over seeds; its 95 % interval and two-sided test from the envs' independent "
    "seeds (standard error from every sample's s^2/n, Welch-Satterthwaite df); an env "
    f"enters where both methods have {MIN_SEEDS} seeds or more; Holm over every test here"
)


def _env_part(env: str, a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    return {
        "env_id": env,
        "n_reference": int(a.size),
        "n_method": int(b.size),
        "diff": float(a.mean() - b.mean()),
    }


def _values(cell: dict[str, Any] | None) -> np.ndarray:
    values = (cell or {}).get("values") or []
    return np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)


def _pair(
    rows: list[dict[str, Any]], reference: str, method: str
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[tuple[np.ndarray, np.ndarray]]]:
    """One row's envs split into those entering the test and those left out (with a cell on
    both sides but fewer than MIN_SEEDS on one), and the entering envs' samples."""
    entered, left_out, samples = [], [], []
    for r in rows:
        a, b = _values(r["cells"].get(reference)), _values(r["cells"].get(method))
        if not a.size or not b.size:
            continue
        part = _env_part(r["env_id"], a, b)
        if min(a.size, b.size) >= MIN_SEEDS:
            entered.append(part)
            samples.append((a, b))
        else:
            left_out.append(part)
    return entered, left_out, samples


def _test(
    row: str, label: str, pair: tuple[str, str], rows: list[dict[str, Any]]
) -> dict[str, Any]:
    """The test of one row and pair; `diff` is the mean over the envs that entered (the
    estimate, also where too few entered to test it), None where none did."""
    reference, method = pair
    entered, left_out, samples = _pair(rows, reference, method)
    result: WelchResult | None = None
    if len(samples) >= MIN_ENVS:
        result = stratified_welch(samples)
    diffs = [p["diff"] for p in entered]
    return {
        "row": row,
        "row_label": label,
        "reference": reference,
        "method": method,
        "envs": entered,
        "left_out": left_out,
        "diff": float(np.mean(diffs)) if diffs else None,
        "diff_lower": None if result is None else result.lower,
        "diff_upper": None if result is None else result.upper,
        "t": None if result is None else result.t,
        "df": None if result is None else result.df,
        "p": None if result is None else result.p,
    }


def _label(test: dict[str, Any], alpha: float) -> str:
    if test["p_adj"] is None:
        return f"not tested ({len(test['envs'])} env(s) with {MIN_SEEDS} seeds a side)"
    word = "significant" if test["p_adj"] <= alpha else "not significant"
    return f"{word} (p_adj = {fmt_p(test['p_adj'])})"


def build_across_envs(
    table: dict[str, Any], reference: str, alpha: float = ALPHA
) -> dict[str, Any] | None:
    """Every (row, other method) of `table` across its envs; None where the table has one
    env or no `reference` column. Rows and methods keep the table's order."""
    envs = list(dict.fromkeys(r["env_id"] for r in table["rows"]))
    if len(envs) < MIN_ENVS or reference not in table["columns"]:
        return None
    by_row: dict[str, list[dict[str, Any]]] = {}
    for r in table["rows"]:
        by_row.setdefault(r["row"], []).append(r)
    tests = [
        _test(row, rows[0]["label"], (reference, method), rows)
        for row, rows in by_row.items()
        for method in table["columns"]
        if method != reference and any(r["cells"].get(method) for r in rows)
    ]
    tested = [t for t in tests if t["p"] is not None]
    for t, p_adj in zip(tested, holm([t["p"] for t in tested]), strict=True):
        t["p_adj"] = p_adj
    for t in tests:
        t.setdefault("p_adj", None)
        t["significant"] = None if t["p_adj"] is None else t["p_adj"] <= alpha
        t["label"] = _label(t, alpha)
        t["family"] = len(tested)
        t["alpha"] = alpha
    return {
        "reference": reference,
        "envs": envs,
        "definition": DEFINITION,
        "tests": tests,
    }
