"""The herd gap over training: each herd run's gap at earlier checkpoints and at its last.

A study's `herd_gap_curve` (worker/rl/study/spec.py) evaluates every run with a herd at
earlier checkpoints: its own herd there and a freshly trained worst adversary with
`herd_gap_curve.evaluate`'s worst_adversary_seeds (the `gap` steps). The last point is the
run's own evaluation, its worst side cut to the same number of seeds (the first ones, as
the earlier points train them), so every point of a curve is the gap over as many fresh
adversaries: the strongest of 3 seeds is a weaker push than the strongest of 10, and a
curve mixing the two would show that, not training.

    gap(t) = min_i R(theta_t, phi_i,t of the run's herd) - min_{s < n} R(theta_t, phi_s)

`build_gap_curve` gives, per env, method and iteration, the mean and 95 % interval over
seeds (report.herd_gap_cell) and lists the points that were not measured and why. Reads
results dicts only (report.load_results); the figure is worker/rl/eval_plots.py's.
"""

from __future__ import annotations

from typing import Any

from worker.rl.report import (
    column_label,
    column_of,
    column_order,
    fmt_interval,
    herd_gap_cell,
)


def gap_at_seeds(r: dict[str, Any], n_seeds: int) -> dict[str, Any] | None:
    """The evaluation's herd gap with its worst side the first `n_seeds` fresh adversaries'
    minimum ({"value", "normalized", "seeds"}); None where it has no herd gap."""
    gap = r.get("herd_gap") or {}
    worst = (r.get("disturbances") or {}).get("worst_adversary")
    if gap.get("value") is None or worst is None:
        return None
    seeds = list(worst["seed_returns"])[:n_seeds]
    value = float(gap["own_herd_min"] - min(seeds))
    reference = (r.get("normalization") or {}).get("reference")
    normalized = float(value / reference) if reference and reference > 0 else None
    return {**gap, "value": value, "normalized": normalized, "seeds": len(seeds)}


def _point(r: dict[str, Any], n_seeds: int) -> dict[str, Any]:
    """A results dict whose herd_gap is its gap over `n_seeds` fresh adversaries."""
    return {**r, "herd_gap": gap_at_seeds(r, n_seeds)}


def build_gap_curve(
    points: list[dict[str, Any]],
    finals: list[dict[str, Any]],
    n_seeds: int,
    not_measured: list[dict[str, Any]],
    interval: str = "student-t",
) -> dict[str, Any]:
    """{"columns", "labels", "seeds", "rows": [{"env_id", "iterations", "cells":
    {column: {iteration: cell}}, "missing"}]}. `points`: the gap steps' results (a checkpoint
    before the last); `finals`: the runs' own evaluations (the last point, cut to `n_seeds`);
    `not_measured`: {"env_id", "method", "train_seed", "iteration", "reason"} of each point
    that was not, listed in its row's `missing` with the finals that have no gap."""
    with_herd = [r for r in finals if r["method"] != "none"]
    runs = [_point(r, n_seeds) for r in points] + [_point(r, n_seeds) for r in with_herd]
    columns = column_order({column_of(r) for r in runs})
    rows = []
    for env in sorted({r["env_id"] for r in runs} | {m["env_id"] for m in not_measured}):
        env_runs = [r for r in runs if r["env_id"] == env]
        iterations = sorted({int(r["iteration"]) for r in env_runs})
        cells = {
            c: {
                str(at): herd_gap_cell(
                    [r for r in env_runs if column_of(r) == c and r["iteration"] == at], interval
                )
                for at in iterations
            }
            for c in columns
        }
        missing = [m for m in not_measured if m["env_id"] == env]
        missing += [
            {
                "method": column_of(r),
                "train_seed": r.get("train_seed"),
                "iteration": r["iteration"],
                "reason": "no herd gap in its evaluation",
            }
            for r in env_runs
            if r["herd_gap"] is None
        ]
        rows.append(
            {
                "env_id": env,
                "iterations": iterations,
                "cells": cells,
                "missing": missing,
                "missing_notes": missing_notes(missing),
            }
        )
    return {
        "definition": "min_i R(theta_t, phi_i,t of the run's own herd) - min over the first "
        f"{n_seeds} worst-adversary seed{'s' if n_seeds != 1 else ''} s of R(theta_t, phi_s), "
        "at the run's checkpoint of "
        "iteration t; mean and 95 % interval over runs (seeds)",
        "seeds": n_seeds,
        "last_point": last_point_note(n_seeds),
        "columns": columns,
        "labels": [column_label(c) for c in columns],
        "rows": rows,
    }


def _fmt(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    normalized = cell["of"] == "normalized"
    value = fmt_interval(cell["mean"], cell["lower"], cell["upper"], 3 if normalized else 1)
    return f"{value if normalized else 'raw ' + value} (n={cell['n']})"


def last_point_note(n_seeds: int) -> str:
    """What a curve's last point is (the report's, the paper page's and the dashboard's
    words, through report.json's `herd_gap_curve.last_point`)."""
    seeds = f"{n_seeds} seed{'s' if n_seeds != 1 else ''}"
    return (
        "The last iteration's point is the run's own evaluation, its worst side cut to the "
        f"first {seeds}, so that every point is over as many fresh adversaries."
    )


def gap_curve_markdown(curve: dict[str, Any]) -> list[str]:
    """Per env a table (rows: iterations; columns: methods) and its not-measured points."""
    lines: list[str] = []
    for row in curve["rows"]:
        env = row["env_id"].removesuffix("-v5")
        lines += [f"{env}:", ""]
        if row["iterations"]:
            lines.append("| Iteration | " + " | ".join(curve["labels"]) + " |")
            lines.append("|" + "---|" * (len(curve["columns"]) + 1))
            for at in row["iterations"]:
                cells = " | ".join(_fmt(row["cells"][c][str(at)]) for c in curve["columns"])
                lines.append(f"| {at} | {cells} |")
            lines.append("")
        else:
            lines += ["No point measured.", ""]
        notes = missing_notes(row["missing"])
        lines += [f"- {note}" for note in notes] + ([""] if notes else [])
    return lines


def missing_notes(missing: list[dict[str, Any]]) -> list[str]:
    """A sentence per reason naming the points not measured, by method, seeds and
    iterations (a row's `missing_notes`: the report's, the page's and the dashboard's)."""
    by_reason: dict[str, dict[tuple[str, tuple[int, ...]], list[str]]] = {}
    for reason, run_points in _missing_runs(missing).items():
        for (method, seed), ats in run_points.items():
            key = (method, tuple(ats))
            by_reason.setdefault(reason, {}).setdefault(key, []).append(str(seed))
    notes = []
    for reason, groups in by_reason.items():
        whats = "; ".join(
            f"{column_label(m)} seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)} "
            f"at {', '.join(map(str, ats))}"
            for (m, ats), seeds in groups.items()
        )
        notes.append(f"Not measured ({reason}): {whats}.")
    return notes


def _missing_runs(missing: list[dict[str, Any]]) -> dict[str, dict[tuple[str, Any], list[int]]]:
    """reason -> (method, seed) -> the iterations not measured, in order."""
    out: dict[str, dict[tuple[str, Any], list[int]]] = {}
    for m in missing:
        runs = out.setdefault(m["reason"], {})
        runs.setdefault((m["method"], m["train_seed"]), []).append(int(m["iteration"]))
    return {r: {k: sorted(v) for k, v in runs.items()} for r, runs in out.items()}
