"""Several runs' evaluations side by side: Table 1, Figure 3 and Figure 4 of the paper.

Inputs are evaluation results (`results.json` of `rolah evaluate`); runs and
checkpoints are evaluated first (`resolve_inputs`). Runs of the same env and
method (and optimizer) are that method's seeds: a table cell is the mean over
them of each run's normalized mean return with a 95 % interval over seeds
(Student t, worker/rl/stats.py), n, and the raw mean return beside it; with a
single run there is no interval, and the cell shows that run's own spread
(over episodes; over adversary seeds for the worst adversary), marked. ROLAH
is compared with every other method per env and disturbance (Welch's test,
Holm over the env's tests). Figures average the normalized grids over a
method's runs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.config import METHODS
from worker.rl.run_dir import latest_checkpoint_file
from worker.rl.stats import LEVEL, compare_methods, fmt_p, mean_interval

FORMAT = "rolah-report"
VERSION = 2
"""2: cells carry a 95 % interval over seeds (lower, upper, interval) and raw returns; the
report carries the comparisons (Welch's test, Holm-adjusted p)."""
REFERENCE_METHOD = "rolah"
"""The method every other is compared with (ROLAH minus the other)."""
METHOD_LABELS = {
    "none": "Baseline (0 adv)",
    "rarl": "RARL (1 adv)",
    "rap": "RAP (population adv)",
    "rolah": "ROLAH",
    "rolah-all": "ROLAH-all",
}
ROW_LABELS = {
    "none": "No disturbance",
    "action_noise": "Action noise",
    "random_adversary": "Random adversary",
    "worst_adversary": "Worst adversary",
}


# -- inputs -------------------------------------------------------------------


def classify(path: str) -> tuple[str, Path]:
    """("results", results.json) or ("checkpoint", file); ValueError for anything else."""
    p = Path(path)
    if p.is_dir() and (p / "results.json").is_file():
        return "results", p / "results.json"
    if p.is_dir():
        ck = latest_checkpoint_file(p)
        if ck is None:
            raise ValueError(
                f"{path}: neither an evaluation (results.json) nor a run (checkpoints/)"
            )
        return "checkpoint", ck
    if p.is_file():
        return ("results", p) if p.suffix == ".json" else ("checkpoint", p)
    raise ValueError(f"{path}: no such file or directory")


def load_results(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or data.get("format") != "rolah-evaluation":
        raise ValueError(f"{path}: not a rolah evaluation (results.json)")
    data["_source"] = str(path.parent)
    return data


def resolve_inputs(
    inputs: list[str],
    spec: dict[str, Any],
    out_dir: str,
    progress: Callable[[int, str, float, str], None] | None = None,
) -> list[dict[str, Any]]:
    """Every input as evaluation results; checkpoints are evaluated into out_dir/evaluations/."""
    from worker.rl.evaluation import evaluate_checkpoint

    kinds = [classify(p) for p in inputs]  # fail on a bad input before any work
    results = []
    for i, (kind, path) in enumerate(kinds):
        if kind == "results":
            results.append(load_results(path))
            continue
        target = os.path.join(out_dir, "evaluations", f"{i:02d}-{_slug(inputs[i])}")

        def report(fraction: float, message: str, i: int = i, path: Path = path) -> None:
            if progress is not None:
                progress(i, str(path), fraction, message)

        r = evaluate_checkpoint(str(path), spec, target, report)
        r["_source"] = target
        results.append(r)
    return results


def _slug(path: str) -> str:
    parts = [p for p in Path(path).parts if p not in ("/", ".", "..")][-2:]
    text = "-".join(parts).removesuffix(".pt")
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text)[:60] or "input"


# -- table --------------------------------------------------------------------


def column_of(r: dict[str, Any]) -> str:
    return (
        r["method"] if r.get("optimizer", "trpo") == "trpo" else f"{r['method']} ({r['optimizer']})"
    )


def column_label(column: str) -> str:
    method, _, rest = column.partition(" ")
    return METHOD_LABELS.get(method, method) + (f" {rest}" if rest else "")


def _column_order(columns: set[str]) -> list[str]:
    def key(c: str) -> tuple[int, str]:
        m = c.partition(" ")[0]
        return (METHODS.index(m) if m in METHODS else len(METHODS), c)

    return sorted(columns, key=key)


def row_keys(r: dict[str, Any]) -> list[str]:
    keys = [k for k in ROW_LABELS if k in r["disturbances"]]
    cross = r["disturbances"].get("cross_herd")
    if cross is not None:
        keys.append(f"cross_herd:{cross['source_method']}")
    return keys


def _entry(r: dict[str, Any], row: str) -> dict[str, Any]:
    return r["disturbances"]["cross_herd" if row.startswith("cross_herd:") else row]


def row_label(row: str, runs: list[dict[str, Any]]) -> str:
    if row.startswith("cross_herd:"):
        return f"Cross-validation: worst of a {row.split(':', 1)[1]} herd"
    if row == "action_noise":
        stds = sorted({_entry(r, row)["noise_std"] for r in runs if row in r["disturbances"]})
        return "Action noise, std " + ", ".join(f"{s:g}" for s in stds)
    return ROW_LABELS[row]


def seed_cell(
    values: list[float], raw_values: list[float] | None = None, interval: str = "student-t"
) -> dict[str, Any]:
    """Mean and 95 % interval over seeds (worker.rl.stats.mean_interval) of one value per run,
    with the raw returns' mean and interval beside when given."""
    iv = mean_interval(values, LEVEL, method=interval)
    cell: dict[str, Any] = {
        "mean": iv.mean,
        "lower": iv.lower,
        "upper": iv.upper,
        "n": iv.n,
        "level": iv.level,
        "interval": iv.method,
        "interval_detail": iv.detail,
        "std": float(np.std(values, ddof=1)) if iv.n > 1 else None,
        "std_ddof": 1,
        "values": [float(v) for v in values],
    }
    if raw_values is not None:
        raw = mean_interval(raw_values, LEVEL, method=interval)
        cell["raw"] = {"mean": raw.mean, "lower": raw.lower, "upper": raw.upper}
        cell["raw_values"] = [float(v) for v in raw_values]
    return cell


def table_cell(
    runs: list[dict[str, Any]], row: str, interval: str = "student-t"
) -> dict[str, Any] | None:
    """One cell over runs (seeds): see seed_cell; None where no run has a normalized value."""
    entries = [_entry(r, row) for r in runs if row in row_keys(r)]
    entries = [e for e in entries if e["normalized_mean"] is not None]
    if not entries:
        return None
    cell = seed_cell(
        [e["normalized_mean"] for e in entries], [e["mean"] for e in entries], interval
    )
    cell["std_over"] = "runs (seeds)"
    if len(entries) == 1:
        cell["within_run_std"] = float(entries[0].get("normalized_std") or 0.0)
        cell["std_over"] = entries[0].get("std_over", "episodes")
    return cell


def build_table(results: list[dict[str, Any]], interval: str = "student-t") -> dict[str, Any]:
    """{"columns": [...], "rows": [{"env_id", "row", "label", "cells": {column: cell}}]};
    interval: "student-t" or "bootstrap" (from 5 seeds on; see worker.rl.stats)."""
    columns = _column_order({column_of(r) for r in results})
    envs = sorted({r["env_id"] for r in results})
    rows = []
    for env in envs:
        env_runs = [r for r in results if r["env_id"] == env]
        keys: list[str] = []
        for r in env_runs:
            keys += [k for k in row_keys(r) if k not in keys]
        for key in keys:
            cells = {
                c: table_cell([r for r in env_runs if column_of(r) == c], key, interval)
                for c in columns
            }
            rows.append(
                {"env_id": env, "row": key, "label": row_label(key, env_runs), "cells": cells}
            )
    return {"columns": columns, "labels": [column_label(c) for c in columns], "rows": rows}


def _fmt(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    raw = f"; raw {cell['raw']['mean']:.1f}" if "raw" in cell else ""
    if cell["lower"] is None:
        spread = cell.get("within_run_std")
        within = "" if spread is None else f" ± {spread:.3f}"
        return f"{cell['mean']:.3f}{within} (n={cell['n']}) †{raw}"
    return f"{cell['mean']:.3f} [{cell['lower']:.3f}, {cell['upper']:.3f}] (n={cell['n']}){raw}"


def table_markdown(table: dict[str, Any]) -> str:
    head = "| Env (disturbance) | " + " | ".join(table["labels"]) + " |"
    lines = [head, "|" + "---|" * (len(table["columns"]) + 1)]
    for row in table["rows"]:
        env = row["env_id"].removesuffix("-v5")
        cells = " | ".join(_fmt(row["cells"][c]) for c in table["columns"])
        lines.append(f"| {env} ({row['label']}) | {cells} |")
    return "\n".join(lines)


def build_comparisons(table: dict[str, Any], reference: str = REFERENCE_METHOD) -> dict[str, Any]:
    """ROLAH (`reference`) against every other column, per env and row: Welch's two-sided
    test on the per-run normalized returns, Holm-adjusted over all the tests of one env."""
    tests: list[dict[str, Any]] = []
    if reference in table["columns"]:
        for env in dict.fromkeys(r["env_id"] for r in table["rows"]):
            rows = [r for r in table["rows"] if r["env_id"] == env]
            cells = {
                r["row"]: {c: (cell or {}).get("values") for c, cell in r["cells"].items()}
                for r in rows
            }
            labels = {r["row"]: r["label"] for r in rows}
            for comp in compare_methods(cells, reference):
                tests.append({"env_id": env, "row_label": labels[comp.row], **comp.to_dict()})
    return {
        "reference": reference,
        "difference": f"{reference} minus the other method (normalized return)",
        "test": "Welch's two-sided t test (unequal variances) over runs (seeds)",
        "correction": "Holm-Bonferroni over every test of one env (family-wise error 0.05)",
        "tests": tests,
    }


def comparisons_markdown(comparisons: dict[str, Any]) -> list[str]:
    ref = METHOD_LABELS.get(comparisons["reference"], comparisons["reference"])
    if not comparisons["tests"]:
        return [f"No {ref} runs to compare with, or no other method beside them."]
    lines = []
    for c in comparisons["tests"]:
        other = column_label(c["method"])
        test = (
            f"t = {c['t']:.2f}, df = {c['df']:.1f}, p = {fmt_p(c['p'])}; "
            if c["t"] is not None
            else ""
        )
        env = c["env_id"].removesuffix("-v5")
        lines.append(
            f"- {env}, {c['row_label']}: {ref} minus {other} {c['diff']:+.3f} ({test}{c['label']})"
        )
    return lines


# -- figures ------------------------------------------------------------------


def mean_grids(results: list[dict[str, Any]]) -> list[tuple[str, list[tuple[str, dict]]]]:
    """Per env, per column: the normalized grid averaged over runs with the same axes."""
    from worker.rl.eval_plots import grid_values

    rows = []
    for env in sorted({r["env_id"] for r in results}):
        panels = []
        for column in _column_order({column_of(r) for r in results if r["env_id"] == env}):
            grids = [
                r["grid"]
                for r in results
                if r["env_id"] == env and column_of(r) == column and r.get("grid")
            ]
            if not grids:
                continue
            same = [
                g
                for g in grids
                if (g["mass"], g["friction"]) == (grids[0]["mass"], grids[0]["friction"])
            ]
            mean = np.nanmean([grid_values(g) for g in same], axis=0)
            panels.append(
                (
                    f"{column_label(column)} (n={len(same)})",
                    {**same[0], "normalized": mean.tolist()},
                )
            )
        if panels:
            rows.append((env, panels))
    return rows


# -- the report -----------------------------------------------------------------


def _normalization_of(r: dict[str, Any]) -> dict[str, Any] | None:
    """The run's normalization as stored (top level, else its first disturbance's)."""
    if isinstance(r.get("normalization"), dict):
        return r["normalization"]
    for entry in r.get("disturbances", {}).values():
        if "normalization" in entry and "reference" in entry:
            return {k: entry.get(k) for k in ("normalization", "reference", "source")}
    return None


def normalization_heading(results: list[dict[str, Any]]) -> str:
    """How the results are normalized, from what they store (Normalization.to_dict): e.g.
    "normalized by the per-env reference score R_ref (Hopper-v5 R_ref = 3234.3; D4RL ...)"
    or "normalized by each agent's nominal return (...)"."""
    by_source: dict[str, dict[str, set[float]]] = {}
    nominal: set[str] = set()
    unknown = False
    for r in results:
        n = _normalization_of(r)
        if n is None:
            unknown = True
        elif n["normalization"] == "nominal":
            nominal.add(str(n.get("source") or "the agent's undisturbed mean return"))
        else:
            source = str(n.get("source") or "source not recorded").removesuffix(f", {r['env_id']}")
            by_source.setdefault(source, {}).setdefault(r["env_id"], set()).add(n["reference"])
    parts = []
    for source, envs in sorted(by_source.items()):
        refs = "; ".join(
            f"{env} R_ref = " + ", ".join(f"{v:.1f}" for v in sorted(values))
            for env, values in sorted(envs.items())
        )
        parts.append(f"by the per-env reference score R_ref ({refs}; {source})")
    for source in sorted(nominal):
        parts.append(f"by each agent's nominal return ({source})")
    if unknown:
        parts.append("by a normalization the results do not record")
    return "normalized " + " and ".join(parts)


def _runs_markdown(results: list[dict[str, Any]], out_dir: str) -> str:
    lines = [
        "| # | env | method | optimizer | train seed | iteration | evaluation |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(results):
        src = os.path.relpath(r.get("_source", "?"), out_dir)
        lines.append(
            f"| {i} | {r['env_id']} | {r['method']} | {r.get('optimizer', '?')} | "
            f"{r.get('train_seed', '?')} | {r.get('iteration', '?')} | {src} |"
        )
    return "\n".join(lines)


def build_report(
    results: list[dict[str, Any]], out_dir: str, command: str = "", interval: str = "student-t"
) -> dict[str, Any]:
    """Write report.md, report.json, heatmaps.png and histograms.png into out_dir;
    interval: "student-t" (default) or "bootstrap" (cells of 5 seeds or more)."""
    from worker.rl.eval_plots import figure_rows

    if not results:
        raise ValueError("no results to report")
    os.makedirs(out_dir, exist_ok=True)
    table = build_table(results, interval)
    comparisons = build_comparisons(table)
    grids = mean_grids(results)
    figures = []
    if grids:
        figure_rows(grids, os.path.join(out_dir, "heatmaps.png"), "heatmap")
        figure_rows(grids, os.path.join(out_dir, "histograms.png"), "histogram")
        figures = ["heatmaps.png", "histograms.png"]
    md = _markdown(results, table, comparisons, figures, out_dir, command)
    Path(out_dir, "report.md").write_text(md)
    report = {
        "format": FORMAT,
        "version": VERSION,
        "command": command,
        "normalization": normalization_heading(results),
        "table": table,
        "comparisons": comparisons,
        "figures": figures,
        "runs": [_run_summary(r, out_dir) for r in results],
    }
    Path(out_dir, "report.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def _run_summary(r: dict[str, Any], out_dir: str) -> dict[str, Any]:
    keys = ("env_id", "method", "optimizer", "train_seed", "iteration", "normalization", "spec")
    out = {k: r.get(k) for k in keys}
    out["evaluation"] = os.path.relpath(r.get("_source", "?"), out_dir)
    out["normalized_means"] = {k: v["normalized_mean"] for k, v in r["disturbances"].items()}
    return out


def _markdown(
    results: list[dict[str, Any]],
    table: dict[str, Any],
    comparisons: dict[str, Any],
    figures: list[str],
    out_dir: str,
    command: str,
) -> str:
    parts = ["# ROLAH robustness report", ""]
    if command:
        parts += ["Generated by:", "", "```", command, "```", ""]
    details = sorted(
        {
            c["interval_detail"]
            for row in table["rows"]
            for c in row["cells"].values()
            if c is not None and c["n"] > 1
        }
    )
    ref = METHOD_LABELS[REFERENCE_METHOD]
    parts += [
        f"## Table 1: return under disturbances, {normalization_heading(results)}",
        "",
        "Normalized return = mean return / reference (docs/evaluation.md). Cells: the mean "
        "over runs (seeds) of each run's normalized mean return, [its 95 % interval over "
        "seeds], (n = runs); raw: the mean raw return over the same runs."
        + (f" Intervals: {'; '.join(details)}." if details else ""),
        "† one run: no interval over seeds; ± is that run's own spread over episodes (worst "
        "adversary: over adversary seeds), not a spread over seeds.",
        "",
        table_markdown(table),
        "",
        f"## Comparisons: {ref} against each other method",
        "",
        f"{ref} minus the other method's mean normalized return, per env and disturbance: "
        "Welch's two-sided t test (unequal variances) over runs (seeds), p-values adjusted "
        "with Holm-Bonferroni over every test of one env (family-wise error 0.05). A pair "
        "with one run on a side is not tested.",
        "",
        *comparisons_markdown(comparisons),
        "",
    ]
    if figures:
        parts += [
            "## Figure 3: normalized return over mass (x) and friction (y) coefficients",
            "",
            "![heatmaps](heatmaps.png)",
            "",
            "## Figure 4: distribution of the grid cells' normalized returns",
            "",
            "![histograms](histograms.png)",
            "",
        ]
    parts += ["## Runs", "", _runs_markdown(results, out_dir), ""]
    return "\n".join(parts)
