"""Several runs' evaluations side by side: Table 1, Figure 3 and Figure 4 of the paper.

Inputs are evaluation results (`results.json` of `rolah evaluate`); runs and
checkpoints are evaluated first (`resolve_inputs`). Runs of the same env and
method (and optimizer) are that method's seeds: a table cell is the mean over
them of each run's normalized mean return with a 95 % interval over seeds
(Student t, worker/rl/stats.py), n, and the raw mean return beside it; with a
single run there is no interval, and the cell shows that run's own spread
(over episodes; over adversary seeds for the worst adversary), marked. ROLAH
is compared with every other method per env and disturbance (Welch's test,
Holm over the env's tests) and, over two envs or more, across envs
(worker/rl/across_envs.py). Table 1 has a row for self-cross-validation
(`own_herd`: each agent against its own run's herd) and two for the mass x friction grid
(each run's mean and 10th percentile of its cells, tested like the others); the herd gap (each
evaluation's `herd_gap`) gets a table of its own, mean and interval over seeds
per method. Figures average the normalized grids over a method's runs, plot
the herd gap per method, and, where a run's directory (metrics.jsonl) is at
hand, the herd's diagnostics over training (spread, near_min, rank
correlation; mean over seeds with the seeds' range as a band).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.across_envs import build_across_envs
from worker.rl.config import METHODS, TrainConfig
from worker.rl.run_dir import latest_checkpoint_file
from worker.rl.stats import LEVEL, compare_methods, fmt_p, mean_interval

FORMAT = "rolah-report"
VERSION = 6
"""2: cells carry a 95 % interval over seeds (lower, upper, interval) and raw returns; the
report carries the comparisons (Welch's test, Holm-adjusted p). 3: the own-herd row, the
herd gap table (`herd_gap`), the herd diagnostics over training (`herd_diagnostics`) and
each run's adversary setting. 4: the grid rows (`grid_mean`, `grid_p10`), in the table
and its tests. 5: each test's 95 % interval of the difference (`diff_lower`, `diff_upper`).
6: the tests across envs (`across_envs`, worker/rl/across_envs.py), over two envs or more."""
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
    "own_herd": "Self-cross-validation: worst of its own herd",
}
GRID_ROWS = {
    "grid_mean": "Mass x friction grid, mean of the cells",
    "grid_p10": "Mass x friction grid, 10th percentile of the cells",
}
"""A run's grid summarized as one value per run (of its normalized cells; of its raw cells
beside where the grid has them), so a grid row is a Table 1 row like a disturbance's."""
ROW_ORDER = (*ROW_LABELS, *GRID_ROWS)
RETENTION_DEFINITION = (
    "retention = the run's mean return under the disturbance / the same evaluation's "
    "undisturbed mean return (scale-free: no reference score enters)"
)
DIAGNOSTICS = ("spread", "near_min", "rank_correlation", "same_worst_k")
"""The herd diagnostics the report reads from metrics.jsonl (worker/rl/herd.py,
herd_diagnostics); the figure plots the first three over training."""
SUMMARIES = (*DIAGNOSTICS, "noise_ratio")
"""The table's columns: the diagnostics and the noise ratio (herd_noise_ratio)."""
DIAGNOSTICS_DEFINITION = (
    "spread = std / |mean| of the agent-phase R-hat over the herd; near_min = members "
    "within epsilon (5 % of |min|) of the minimum, out of m; rank correlation = Spearman's "
    "rho between the adversary-phase and agent-phase rankings; same worst-k = the fraction "
    "of iterations whose two phases chose the same worst-k; noise ratio = the members' mean "
    "jackknife standard error of R-hat over the std of R-hat across the herd (near 1: the "
    "members differ by about one estimate's noise)."
)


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
    data["_run_dir"] = run_dir_of(data.get("checkpoint"))
    return data


def run_dir_of(checkpoint: str | Path | None) -> str | None:
    """The run directory of a checkpoint `RUN/checkpoints/iter-N.pt`, where RUN still has
    its metrics.jsonl (the herd diagnostics' source); None otherwise."""
    if not checkpoint:
        return None
    ck = Path(checkpoint)
    run = ck.parent.parent
    if ck.parent.name == "checkpoints" and (run / "metrics.jsonl").is_file():
        return str(run)
    return None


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
        r["_run_dir"] = run_dir_of(path)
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


def column_order(columns: set[str]) -> list[str]:
    def key(c: str) -> tuple[int, str]:
        m = c.partition(" ")[0]
        return (METHODS.index(m) if m in METHODS else len(METHODS), c)

    return sorted(columns, key=key)


def row_keys(r: dict[str, Any]) -> list[str]:
    keys = [k for k in ROW_LABELS if k in r["disturbances"]]
    keys += list(GRID_ROWS) if r.get("grid") else []
    cross = r["disturbances"].get("cross_herd")
    if cross is not None:
        keys.append(f"cross_herd:{cross['source_method']}")
    return keys


def _row_rank(row: str) -> int:
    return ROW_ORDER.index(row) if row in ROW_ORDER else len(ROW_ORDER)


def grid_entry(grid: dict[str, Any], row: str) -> dict[str, Any]:
    """A grid row's value for one run: the mean (`grid_mean`) or 10th percentile
    (`grid_p10`) of its normalized cells (NaN cells left out), its raw cells' beside
    (`mean`; None where the grid has no raw returns)."""
    from worker.rl.eval_plots import grid_values

    def summary(v: np.ndarray) -> float:
        return float(np.nanmean(v) if row == "grid_mean" else np.nanpercentile(v, 10))

    raw = grid.get("returns")
    return {
        "normalized_mean": summary(grid_values(grid)),
        "mean": None if raw is None else summary(np.array(raw, dtype=np.float64)),
        "normalized_std": None,
        "std_over": "no spread: one value per run, a summary of its grid's cells",
    }


def _entry(r: dict[str, Any], row: str) -> dict[str, Any]:
    if row in GRID_ROWS:
        return grid_entry(r["grid"], row)
    return r["disturbances"]["cross_herd" if row.startswith("cross_herd:") else row]


def row_label(row: str, runs: list[dict[str, Any]]) -> str:
    if row in GRID_ROWS:
        return GRID_ROWS[row]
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


def retention_of(r: dict[str, Any], row: str) -> float | None:
    """A run's retention on a row: the row's mean return over the same evaluation's
    undisturbed mean (its record's `retention` where the evaluation stored one; a grid row:
    the summary of its raw cells); None for the undisturbed row itself, without a raw
    return, or without a positive undisturbed mean."""
    if row == "none":
        return None
    entry = _entry(r, row)
    if entry.get("retention") is not None:
        return float(entry["retention"])
    undisturbed = (r["disturbances"].get("none") or {}).get("mean")
    if entry.get("mean") is None or undisturbed is None or not undisturbed > 0:
        return None
    return float(entry["mean"]) / float(undisturbed)


def _retention_cell(runs: list[dict[str, Any]], row: str, interval: str) -> dict[str, Any] | None:
    values = [retention_of(r, row) for r in runs]
    if not values or any(v is None for v in values):
        return None
    cell = seed_cell([float(v) for v in values if v is not None], interval=interval)
    cell["definition"] = RETENTION_DEFINITION
    return cell


def table_cell(
    runs: list[dict[str, Any]], row: str, interval: str = "student-t"
) -> dict[str, Any] | None:
    """One cell over runs (seeds): see seed_cell; None where no run has a normalized value.
    Its `retention` (where every run has one): seed_cell of the runs' retentions."""
    runs = [r for r in runs if row in row_keys(r) and _entry(r, row)["normalized_mean"] is not None]
    entries = [_entry(r, row) for r in runs]
    if not entries:
        return None
    raw = [e["mean"] for e in entries]
    cell = seed_cell(
        [e["normalized_mean"] for e in entries],
        raw if all(v is not None for v in raw) else None,
        interval,
    )
    cell["std_over"] = "runs (seeds)"
    if len(entries) == 1:
        spread = entries[0].get("normalized_std", 0.0)
        if spread is not None:  # a grid row has no spread within its one run
            cell["within_run_std"] = float(spread)
        cell["std_over"] = entries[0].get("std_over", "episodes")
    retention = _retention_cell(runs, row, interval)
    if retention is not None:
        cell["retention"] = retention
    return cell


def build_table(results: list[dict[str, Any]], interval: str = "student-t") -> dict[str, Any]:
    """{"columns": [...], "rows": [{"env_id", "row", "label", "cells": {column: cell}}]};
    interval: "student-t" or "bootstrap" (from 5 seeds on; see worker.rl.stats)."""
    columns = column_order({column_of(r) for r in results})
    envs = sorted({r["env_id"] for r in results})
    rows = []
    for env in envs:
        env_runs = [r for r in results if r["env_id"] == env]
        keys: list[str] = []
        for r in env_runs:
            keys += [k for k in row_keys(r) if k not in keys]
        for key in sorted(keys, key=_row_rank):  # stable: cross rows last, as they came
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


def fmt_retention(cell: dict[str, Any] | None, single: str = " †") -> str:
    """A cell's retention over seeds with its interval; `single` marks a one-seed cell."""
    kept = (cell or {}).get("retention")
    if kept is None:
        return "-"
    if kept["lower"] is None:
        return f"{kept['mean']:.3f} (n={kept['n']}){single}"
    return f"{kept['mean']:.3f} [{kept['lower']:.3f}, {kept['upper']:.3f}] (n={kept['n']})"


def table_markdown(table: dict[str, Any]) -> str:
    """The table, each row with a retention row after it where a cell has a retention."""
    head = "| Env (disturbance) | " + " | ".join(table["labels"]) + " |"
    lines = [head, "|" + "---|" * (len(table["columns"]) + 1)]
    for row in table["rows"]:
        env = row["env_id"].removesuffix("-v5")
        cells = " | ".join(_fmt(row["cells"][c]) for c in table["columns"])
        lines.append(f"| {env} ({row['label']}) | {cells} |")
        if any((c or {}).get("retention") for c in row["cells"].values()):
            kept = " | ".join(fmt_retention(row["cells"][c]) for c in table["columns"])
            lines.append(f"| {env} ({row['label']}: retention) | {kept} |")
    return "\n".join(lines)


def build_retention_comparisons(
    table: dict[str, Any], reference: str = REFERENCE_METHOD
) -> dict[str, Any]:
    """ROLAH against every other column on each row's retention (build_comparisons on the
    cells' `retention`), Holm over every retention test of one env: a family of its own."""
    rows = [
        {**r, "cells": {c: (cell or {}).get("retention") for c, cell in r["cells"].items()}}
        for r in table["rows"]
    ]
    out = build_comparisons({**table, "rows": rows}, reference)
    out["difference"] = f"{reference} minus the other method (retention)"
    out["correction"] = "Holm-Bonferroni over every retention test of one env (exploratory)"
    return out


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
        "interval": "Welch's 95 % interval of the difference, per test (not adjusted)",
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
        diff = f"{c['diff']:+.3f}"
        if c["diff_lower"] is not None:
            diff += f" [{c['diff_lower']:+.3f}, {c['diff_upper']:+.3f}]"
        lines.append(f"- {env}, {c['row_label']}: {ref} minus {other} {diff} ({test}{c['label']})")
    return lines


def retention_markdown(retention: dict[str, Any]) -> str:
    """report.md's section on the retention tests (build_retention_comparisons)."""
    lines = [
        "## Comparisons on retention (exploratory)",
        "",
        f"{RETENTION_DEFINITION.capitalize()}. ROLAH minus the other method's mean "
        "retention, Welch's test per env and disturbance, Holm over the env's retention "
        "tests; the study's primary endpoints, where it declares them, are reported apart.",
        "",
        *comparisons_markdown(retention),
    ]
    return "\n".join(lines) + "\n\n"


def across_envs_markdown(across: dict[str, Any]) -> str:
    """report.md's section on the tests across envs (worker/rl/across_envs.py)."""
    ref = METHOD_LABELS.get(across["reference"], across["reference"])
    lines = [
        f"## Across envs: {ref} against each other method",
        "",
        f"{across['definition'].capitalize()}. Envs as env (seeds of {ref}, of the other).",
        "",
    ]
    for t in across["tests"]:
        envs = ", ".join(f"{e['env_id']} ({e['n_reference']}, {e['n_method']})" for e in t["envs"])
        diff = "-" if t["diff"] is None else f"{t['diff']:+.3f}"
        if t["p"] is not None:
            diff += f" [{t['diff_lower']:+.3f}, {t['diff_upper']:+.3f}]"
            diff += f"; t = {t['t']:.2f}, df = {t['df']:.1f}, p = {fmt_p(t['p'])}"
        out = ", ".join(
            f"{e['env_id']} ({e['n_reference']}, {e['n_method']})" for e in t["left_out"]
        )
        other = column_label(t["method"])
        lines.append(
            f"- {t['row_label']}: {ref} minus {other} {diff} over {envs or 'no env'}"
            + (f", left out {out}" if out else "")
            + f" ({t['label']})"
        )
    return "\n".join(lines) + "\n\n"


# -- the herd gap -------------------------------------------------------------


def herd_gap_cell(runs: list[dict[str, Any]], interval: str = "student-t") -> dict[str, Any] | None:
    """The herd gap over runs (seeds) that measured it: seed_cell of the normalized gaps
    with the raw gaps beside (`of`: "normalized"); of the raw gaps alone (`of`: "raw") where
    a run has no normalized value; None where no run measured it."""
    gaps = [r["herd_gap"] for r in runs if (r.get("herd_gap") or {}).get("value") is not None]
    if not gaps:
        return None
    raw = [g["value"] for g in gaps]
    if all(g.get("normalized") is not None for g in gaps):
        cell = seed_cell([g["normalized"] for g in gaps], raw, interval)
        cell["of"] = "normalized"
    else:
        cell = seed_cell(raw, interval=interval)
        cell["of"] = "raw"
    cell["seeds"] = [g.get("seeds") for g in gaps]
    cell["herd_sizes"] = [g.get("herd_size") for g in gaps]
    return cell


def build_herd_gap(results: list[dict[str, Any]], interval: str = "student-t") -> dict[str, Any]:
    """{"columns", "labels", "rows": [{"env_id", "cells": {column: cell}, "missing": [...]}]}:
    per env and method, the herd gap over seeds (herd_gap_cell); `missing` lists the runs
    without one and why (no herd, no worst-adversary test, other bounds)."""
    columns = column_order({column_of(r) for r in results})
    rows = []
    for env in sorted({r["env_id"] for r in results}):
        env_runs = [r for r in results if r["env_id"] == env]
        cells = {
            c: herd_gap_cell([r for r in env_runs if column_of(r) == c], interval) for c in columns
        }
        missing = [
            {
                "method": column_of(r),
                "train_seed": r.get("train_seed"),
                "reason": (r.get("herd_gap") or {}).get("reason", "no herd_gap in the results"),
            }
            for r in env_runs
            if (r.get("herd_gap") or {}).get("value") is None
        ]
        rows.append({"env_id": env, "cells": cells, "missing": missing})
    return {
        "definition": "min_i R(theta, phi_i of the run's own herd) - min_s R(theta, "
        "worst-adversary seed s), per run; mean and 95 % interval over runs (seeds)",
        "columns": columns,
        "labels": [column_label(c) for c in columns],
        "rows": rows,
    }


def fmt_interval(mean: float, lower: float | None, upper: float | None, digits: int) -> str:
    if lower is None or upper is None:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{lower:.{digits}f}, {upper:.{digits}f}]"


def _fmt_gap(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "-"
    one = " †" if cell["lower"] is None else ""
    if cell["of"] == "raw":
        value = fmt_interval(cell["mean"], cell["lower"], cell["upper"], 1)
        return f"raw {value} (n={cell['n']}){one}"
    raw = cell["raw"]
    return (
        f"{fmt_interval(cell['mean'], cell['lower'], cell['upper'], 3)} (n={cell['n']}){one}; "
        f"raw {fmt_interval(raw['mean'], raw['lower'], raw['upper'], 1)}"
    )


def herd_gap_markdown(gap: dict[str, Any]) -> list[str]:
    head = "| Env | " + " | ".join(gap["labels"]) + " |"
    lines = [head, "|" + "---|" * (len(gap["columns"]) + 1)]
    for row in gap["rows"]:
        cells = " | ".join(_fmt_gap(row["cells"][c]) for c in gap["columns"])
        lines.append(f"| {row['env_id'].removesuffix('-v5')} | {cells} |")
    notes = [
        f"- {row['env_id'].removesuffix('-v5')}, {column_label(m['method'])} seed "
        f"{m['train_seed']}: no herd gap ({m['reason']})"
        for row in gap["rows"]
        for m in row["missing"]
    ]
    return [*lines, *([""] + notes if notes else [])]


# -- the herd's diagnostics over training ----------------------------------------


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """A run's metrics.jsonl, one record per iteration (a repeated iteration: the last). A
    torn last line (a run still writing) is left out; a torn line before it is an error."""
    lines = [ln for ln in Path(run_dir, "metrics.jsonl").read_text().splitlines() if ln.strip()]
    by_iteration: dict[int, dict[str, Any]] = {}
    for n, line in enumerate(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines) - 1:
                break
            raise ValueError(f"{run_dir}/metrics.jsonl: line {n + 1} is not JSON") from None
        by_iteration[int(record["iteration"])] = record
    return [by_iteration[i] for i in sorted(by_iteration)]


def run_diagnostics(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """One run's herd diagnostics per iteration ({"iterations", "m", name: [values]}, None
    where undefined); None for a run with no herd of two or more (none, rarl) or no
    diagnostics recorded (metrics written before them)."""
    kept = [r for r in records if r.get("herd") and len(r.get("adversary_returns") or []) > 1]
    if not kept:
        return None
    out: dict[str, Any] = {
        "iterations": [int(r["iteration"]) for r in kept],
        "m": max(len(r["adversary_returns"]) for r in kept),
    }
    for name in DIAGNOSTICS:
        values = [r["herd"].get(name) for r in kept]
        out[name] = [None if v is None else float(v) for v in values]
    out["noise_ratio"] = [herd_noise_ratio(r) for r in kept]
    return out


def herd_noise_ratio(record: dict[str, Any]) -> float | None:
    """One iteration's mean jackknife standard error of the members' R-hat
    (`adversary_return_errors`) over the standard deviation of R-hat across the herd
    (`adversary_returns`): near 1, the members differ by about one estimate's noise, and
    the worst-k is drawn by noise as much as by the adversaries. None without a herd of two
    or more, without errors, or when every estimate is equal."""
    values, errors = record.get("adversary_returns") or [], record.get("adversary_return_errors")
    if len(values) < 2 or not errors or any(e is None for e in errors):
        return None
    spread = float(np.std(values))
    return float(np.mean(errors)) / spread if spread > 0 else None


def _mean_of(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def build_herd_diagnostics(
    results: list[dict[str, Any]], interval: str = "student-t"
) -> list[dict[str, Any]]:
    """Per env and method, every run (with a run directory) whose metrics carry the herd's
    diagnostics: the per-iteration curves (each run's, for the figure) and a summary cell
    per diagnostic, the mean over iterations of each run, then seed_cell over runs."""
    out = []
    for g in run_groups(results):
        runs = []
        for d, records in zip(g["dirs"], g["records"], strict=True):
            diag = run_diagnostics(records)
            if diag is not None:
                runs.append({"run_dir": d, **diag})
        if not runs:
            continue
        summary: dict[str, Any] = {}
        for name in SUMMARIES:
            means = [m for m in (_mean_of(run[name]) for run in runs) if m is not None]
            summary[name] = seed_cell(means, interval=interval) if means else None
        m = sorted({run["m"] for run in runs})
        out.append({**_group_id(g), "m": m, "runs": runs, "summary": summary})
    return out


def _group_id(g: dict[str, Any]) -> dict[str, Any]:
    return {"env_id": g["env_id"], "column": g["column"], "label": g["label"]}


def herd_diagnostics_markdown(diagnostics: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| Env | method | runs | m | spread | near_min | rank correlation | same worst-k "
        "| noise ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for d in diagnostics:
        cells = []
        for name in SUMMARIES:
            c = d["summary"][name]
            cells.append(
                "-"
                if c is None
                else f"{fmt_interval(c['mean'], c['lower'], c['upper'], 3)} (n={c['n']})"
            )
        m = ", ".join(str(v) for v in d["m"])
        env = d["env_id"].removesuffix("-v5")
        lines.append(
            f"| {env} | {d['label']} | {len(d['runs'])} | {m} | " + " | ".join(cells) + " |"
        )
    return lines


# -- figures ------------------------------------------------------------------


def mean_grids(results: list[dict[str, Any]]) -> list[tuple[str, list[tuple[str, dict]]]]:
    """Per env, per column: the normalized grid averaged over runs with the same axes."""
    from worker.rl.eval_plots import grid_values

    rows = []
    for env in sorted({r["env_id"] for r in results}):
        panels = []
        for column in column_order({column_of(r) for r in results if r["env_id"] == env}):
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


def adversary_setting_of(r: dict[str, Any]) -> dict[str, Any] | None:
    """The run's adversary setting as its results record it (`adversary`), else as its
    stored config implies (evaluations written before the header carried it); None where
    neither says."""
    if isinstance(r.get("adversary"), dict):
        return r["adversary"]
    if isinstance(r.get("config"), dict):
        try:
            return TrainConfig.from_dict(r["config"]).adversary_setting()
        except (TypeError, ValueError):  # ConfigError is a ValueError
            return None
    return None


def adversary_text(r: dict[str, Any]) -> str:
    """The run's adversary (preset, bodies, bound per axis) and, where this evaluation's
    random and worst adversaries used another bound, that one: "rarl-paper: foot, 5 N"."""
    setting = adversary_setting_of(r)
    if setting is None:
        return "not recorded"
    text = f"{setting['preset']}: {', '.join(setting['bodies'])}, {setting['force_bound']:g} N"
    used = r.get("force_bound")
    if isinstance(used, int | float) and used != setting["force_bound"]:
        text += f" (evaluated at {used:g} N)"
    return text


def _runs_markdown(results: list[dict[str, Any]], out_dir: str) -> str:
    lines = [
        "| # | env | method | optimizer | train seed | iteration | adversary | evaluation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(results):
        src = os.path.relpath(r.get("_source", "?"), out_dir)
        lines.append(
            f"| {i} | {r['env_id']} | {r['method']} | {r.get('optimizer', '?')} | "
            f"{r.get('train_seed', '?')} | {r.get('iteration', '?')} | {adversary_text(r)} | "
            f"{src} |"
        )
    return "\n".join(lines)


def build_report(
    results: list[dict[str, Any]], out_dir: str, command: str = "", interval: str = "student-t"
) -> dict[str, Any]:
    """Write report.md, report.json and the figures into out_dir: heatmaps.png and
    histograms.png (with grids), herd_gap.png (with herd gaps), herd_diagnostics.png (with
    run directories whose metrics carry the herd's diagnostics); interval: "student-t"
    (default) or "bootstrap" (cells of 5 seeds or more)."""
    from worker.rl.eval_plots import figure_rows, herd_diagnostics_figure, herd_gap_figure
    from worker.rl.learning_curves import build_learning_curves, learning_curves_figure

    if not results:
        raise ValueError("no results to report")
    os.makedirs(out_dir, exist_ok=True)
    table = build_table(results, interval)
    comparisons = build_comparisons(table)
    retention = build_retention_comparisons(table)
    across = build_across_envs(table, REFERENCE_METHOD)
    gap = build_herd_gap(results, interval)
    diagnostics = build_herd_diagnostics(results, interval)
    grids = mean_grids(results)
    figures = []
    if grids:
        figure_rows(grids, os.path.join(out_dir, "heatmaps.png"), "heatmap")
        figure_rows(grids, os.path.join(out_dir, "histograms.png"), "histogram")
        figures = ["heatmaps.png", "histograms.png"]
    if any(cell is not None for row in gap["rows"] for cell in row["cells"].values()):
        herd_gap_figure(gap, os.path.join(out_dir, "herd_gap.png"))
        figures.append("herd_gap.png")
    if diagnostics:
        herd_diagnostics_figure(diagnostics, os.path.join(out_dir, "herd_diagnostics.png"))
        figures.append("herd_diagnostics.png")
    curves = build_learning_curves(run_groups(results))
    if curves:
        learning_curves_figure(curves, os.path.join(out_dir, "learning_curves.png"))
        figures.append("learning_curves.png")
    md = _markdown(results, table, comparisons, gap, diagnostics, figures, out_dir, command)
    md = md.replace("\n## Herd gap", "\n" + retention_markdown(retention) + "## Herd gap", 1)
    if across is not None:
        md = md.replace("\n## Herd gap", "\n" + across_envs_markdown(across) + "## Herd gap", 1)
    md = md.replace("\n## Runs\n", "\n" + "\n".join(_curves_markdown(curves)) + "## Runs\n", 1)
    Path(out_dir, "report.md").write_text(md)
    report = {
        "format": FORMAT,
        "version": VERSION,
        "command": command,
        "normalization": normalization_heading(results),
        "table": table,
        "comparisons": comparisons,
        "retention_comparisons": retention,
        **({"across_envs": across} if across is not None else {}),
        "herd_gap": gap,
        "herd_diagnostics": [
            {**d, "runs": [_relative_run(run, out_dir) for run in d["runs"]]} for d in diagnostics
        ],
        "learning_curves": curves,
        "figures": figures,
        "runs": [_run_summary(r, out_dir) for r in results],
    }
    Path(out_dir, "report.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def _relative_run(run: dict[str, Any], out_dir: str) -> dict[str, Any]:
    return {**run, "run_dir": os.path.relpath(run["run_dir"], out_dir)}


def _run_summary(r: dict[str, Any], out_dir: str) -> dict[str, Any]:
    keys = (
        "env_id",
        "method",
        "optimizer",
        "train_seed",
        "iteration",
        "normalization",
        "spec",
        "force_bound",
        "bodies",
    )
    out = {k: r.get(k) for k in keys}
    out["adversary"] = adversary_setting_of(r)
    out["evaluation"] = os.path.relpath(r.get("_source", "?"), out_dir)
    run_dir = r.get("_run_dir")
    out["run_dir"] = os.path.relpath(run_dir, out_dir) if run_dir else None
    out["normalized_means"] = {k: v["normalized_mean"] for k, v in r["disturbances"].items()}
    out["herd_gap"] = (r.get("herd_gap") or {}).get("value")
    return out


def run_groups(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per env and method, each of its runs that has a run directory (a result counted once
    per directory): {"env_id", "column", "label", "dirs", "records": each metrics.jsonl}."""
    out = []
    for env in sorted({r["env_id"] for r in results}):
        for column in column_order({column_of(r) for r in results if r["env_id"] == env}):
            dirs = dict.fromkeys(
                r["_run_dir"]
                for r in results
                if r["env_id"] == env and column_of(r) == column and r.get("_run_dir")
            )
            if dirs:
                records = [read_metrics(d) for d in dirs]
                label = column_label(column)
                group = {"env_id": env, "column": column, "label": label}
                out.append({**group, "dirs": list(dirs), "records": records})
    return out


def _curves_markdown(curves: list[dict[str, Any]]) -> list[str]:
    from worker.rl.learning_curves import learning_curves_markdown

    if not curves:
        return []
    return [
        "## Learning curves over seeds",
        "",
        "From each run's metrics.jsonl: per training iteration the mean over the runs "
        "(seeds) of the undisturbed return and of the worst-k mean (ROLAH, ROLAH-all), "
        "band: the 95 % interval (Student's t over the seeds; none where one seed). The "
        "table: the last iteration's cell, mean [95 % interval] (n = seeds).",
        "",
        *learning_curves_markdown(curves),
        "",
        "![learning curves](learning_curves.png)",
        "",
    ]


def _markdown(
    results: list[dict[str, Any]],
    table: dict[str, Any],
    comparisons: dict[str, Any],
    gap: dict[str, Any],
    diagnostics: list[dict[str, Any]],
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
        "adversary: over adversary seeds), not a spread over seeds. Self-cross-validation: "
        "each agent against the worst member of its own run's herd (the appendix's test).",
        "Adversaries (the run's preset: bodies, bound per axis): "
        + "; ".join(
            f"{text} ({n} run{'s' if n > 1 else ''})"
            for text, n in sorted(_count(adversary_text(r) for r in results).items())
        )
        + ".",
        "",
        table_markdown(table),
        "",
        f"## Comparisons: {ref} against each other method",
        "",
        f"{ref} minus the other method's mean normalized return, per env and disturbance: "
        "Welch's two-sided t test (unequal variances) over runs (seeds), p-values adjusted "
        "with Holm-Bonferroni over every test of one env (family-wise error 0.05), and the "
        "difference's 95 % Welch interval [lower, upper], per test (not adjusted). A pair "
        "with one run on a side is not tested.",
        "",
        *comparisons_markdown(comparisons),
        "",
    ]
    parts += [
        "## Herd gap: the own herd's worst member minus the strongest fresh adversary",
        "",
        "herd_gap = min_i R(theta, phi_i of the run's own herd) - min_s R(theta, phi_s "
        "fresh), the empirical counterpart of Theorem 1's approximation error "
        "(docs/evaluation.md). Positive: the fresh worst adversary found a stronger push "
        "than any herd member. Cells: the mean over runs (seeds) of each run's normalized "
        "gap [95 % interval over seeds] (n = runs); raw: the gap in return, mean [interval]; "
        "† one run, no interval.",
        "",
        *herd_gap_markdown(gap),
        "",
    ]
    if "herd_gap.png" in figures:
        parts += ["![herd gap](herd_gap.png)", ""]
    if diagnostics:
        parts += [
            "## The herd's diagnostics over training",
            "",
            f"From each run's metrics.jsonl (docs/rl-core.md): {DIAGNOSTICS_DEFINITION} "
            "Cells: the mean over iterations of each run, then the mean [95 % interval] "
            "over runs (seeds). Figure: the mean over seeds per iteration, the band the "
            "seeds' range.",
            "",
            *herd_diagnostics_markdown(diagnostics),
            "",
            "![herd diagnostics](herd_diagnostics.png)",
            "",
        ]
    if "heatmaps.png" in figures:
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


def _count(items: Iterable[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for item in items:
        counts[item] = counts.get(item, 0) + 1
    return counts
