"""Several runs' evaluations side by side: Table 1, Figure 3 and Figure 4 of the paper.

Inputs are evaluation results (`results.json` of `rolah evaluate`); runs and
checkpoints are evaluated first (`resolve_inputs`). Runs of the same env and
method (and optimizer) are that method's seeds: a table cell is the mean +-
std (ddof=0) over them of each run's normalized mean return; with a single
run, the +- is that run's own spread (over episodes; over adversary seeds for
the worst adversary) and the cell is marked. Figures average the normalized
grids over a method's runs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.config import METHODS

FORMAT = "rolah-report"
VERSION = 1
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


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = sorted((run_dir / "checkpoints").glob("iter-*.pt"))
    return found[-1] if found else None


def classify(path: str) -> tuple[str, Path]:
    """("results", results.json) or ("checkpoint", file); ValueError for anything else."""
    p = Path(path)
    if p.is_dir() and (p / "results.json").is_file():
        return "results", p / "results.json"
    if p.is_dir():
        ck = latest_checkpoint(p)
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


def table_cell(runs: list[dict[str, Any]], row: str) -> dict[str, Any] | None:
    entries = [_entry(r, row) for r in runs if row in row_keys(r)]
    values = [e["normalized_mean"] for e in entries if e["normalized_mean"] is not None]
    if not values:
        return None
    cell = {
        "mean": float(np.mean(values)),
        "std": float(np.std(values)),
        "n": len(values),
        "values": values,
        "raw_means": [e["mean"] for e in entries],
        "std_over": "runs (seeds)",
    }
    if len(values) == 1:
        cell["std"] = float(entries[0]["normalized_std"] or 0.0)
        cell["std_over"] = entries[0].get("std_over", "episodes")
    return cell


def build_table(results: list[dict[str, Any]]) -> dict[str, Any]:
    """{"columns": [...], "rows": [{"env_id", "row", "label", "cells": {column: cell}}]}."""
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
                c: table_cell([r for r in env_runs if column_of(r) == c], key) for c in columns
            }
            rows.append(
                {"env_id": env, "row": key, "label": row_label(key, env_runs), "cells": cells}
            )
    return {"columns": columns, "labels": [column_label(c) for c in columns], "rows": rows}


def _fmt(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    mark = "" if cell["n"] > 1 else " †"
    return f"{cell['mean']:.3f} ± {cell['std']:.3f} (n={cell['n']}){mark}"


def table_markdown(table: dict[str, Any]) -> str:
    head = "| Env (disturbance) | " + " | ".join(table["labels"]) + " |"
    lines = [head, "|" + "---|" * (len(table["columns"]) + 1)]
    for row in table["rows"]:
        env = row["env_id"].removesuffix("-v5")
        cells = " | ".join(_fmt(row["cells"][c]) for c in table["columns"])
        lines.append(f"| {env} ({row['label']}) | {cells} |")
    return "\n".join(lines)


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


def _normalizations(results: list[dict[str, Any]]) -> list[str]:
    seen: dict[tuple[str, str, float], dict[str, Any]] = {}
    for r in results:
        n = r["normalization"]
        key = (r["env_id"], n["normalization"], round(n["reference"], 6))
        seen.setdefault(key, n)
    lines = []
    for (env, kind, _), n in sorted(seen.items()):
        lines.append(f"- {env}: divided by {n['reference']:.1f} ({kind}: {n['source']})")
    return lines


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


def build_report(results: list[dict[str, Any]], out_dir: str, command: str = "") -> dict[str, Any]:
    """Write report.md, report.json, heatmaps.png and histograms.png into out_dir."""
    from worker.rl.eval_plots import figure_rows

    if not results:
        raise ValueError("no results to report")
    os.makedirs(out_dir, exist_ok=True)
    table = build_table(results)
    grids = mean_grids(results)
    figures = []
    if grids:
        figure_rows(grids, os.path.join(out_dir, "heatmaps.png"), "heatmap")
        figure_rows(grids, os.path.join(out_dir, "histograms.png"), "histogram")
        figures = ["heatmaps.png", "histograms.png"]
    md = _markdown(results, table, figures, out_dir, command)
    Path(out_dir, "report.md").write_text(md)
    report = {
        "format": FORMAT,
        "version": VERSION,
        "command": command,
        "table": table,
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
    figures: list[str],
    out_dir: str,
    command: str,
) -> str:
    parts = ["# ROLAH robustness report", ""]
    if command:
        parts += ["Generated by:", "", "```", command, "```", ""]
    parts += [
        "Normalized return = mean return / reference (docs/evaluation.md); per env:",
        "",
        *_normalizations(results),
        "",
        "## Table 1: normalized return under disturbances",
        "",
        "Cells: mean ± std over runs (seeds) of each run's normalized mean return, n = runs.",
        "† one run: ± is that run's spread over episodes (worst adversary: over adversary seeds).",
        "",
        table_markdown(table),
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
