"""Learning curves with bands over seeds: per env and method, each training iteration's mean
over the runs (seeds) of a metric and its 95 % interval (Student's t over the seeds that
reached that iteration; no band where fewer than two did).

The metrics, from each run's metrics.jsonl (the run directory a result's checkpoint lies
in, report.run_dir_of):
- `undisturbed_return`: R-hat of the agent alone (the agent-phase collection's
  undisturbed group, worker/rl/estimators.py), every method;
- `worst_k_mean`: the mean R-hat of the k adversaries the agent trained against (ROLAH and
  ROLAH-all only; None elsewhere).

`build_learning_curves(groups)` (report.py groups the results' runs) gives the JSON
(report.json's `learning_curves`);
`learning_curves_figure` draws learning_curves.png (a row per env, a panel per metric).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.stats import LEVEL, mean_interval

METRICS = {
    "undisturbed_return": "undisturbed return (R-hat)",
    "worst_k_mean": "worst-k mean return (R-hat)",
}


def curve_over_seeds(runs: list[dict[int, float]]) -> dict[str, list[Any]]:
    """{iteration: value} per run -> per iteration the mean, 95 % interval and n over the
    runs that have a finite value there."""
    iterations = sorted({i for run in runs for i in run})
    out: dict[str, list[Any]] = {"iterations": [], "mean": [], "lower": [], "upper": [], "n": []}
    for i in iterations:
        values = [run[i] for run in runs if i in run and np.isfinite(run[i])]
        if not values:
            continue
        iv = mean_interval(values, LEVEL)
        out["iterations"].append(i)
        out["mean"].append(iv.mean)
        out["lower"].append(iv.lower)
        out["upper"].append(iv.upper)
        out["n"].append(iv.n)
    return out


def _run_series(records: list[dict[str, Any]], metric: str) -> dict[int, float]:
    return {int(r["iteration"]): float(r[metric]) for r in records if r.get(metric) is not None}


def build_learning_curves(groups: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`groups`: per env and method {"env_id", "column", "label", "records": each run's
    metrics.jsonl records}; returns them with each metric's curve over seeds instead."""
    out = []
    for g in groups:
        curves = {}
        for metric in METRICS:
            series = [s for s in (_run_series(rec, metric) for rec in g["records"]) if s]
            if series:
                curves[metric] = curve_over_seeds(series)
        if not curves:  # runs recorded before these metrics
            continue
        entry = {"env_id": g["env_id"], "column": g["column"], "label": g["label"]}
        out.append({**entry, "runs": len(g["records"]), "curves": curves})
    return out


def learning_curves_figure(curves: list[dict[str, Any]], path: str | Path) -> None:
    """A row per env, a panel per metric; per method the mean over seeds and its band."""
    from matplotlib.ticker import MaxNLocator

    from worker.rl.eval_plots import DPI, plt

    envs = list(dict.fromkeys(c["env_id"] for c in curves))
    names = [m for m in METRICS if any(m in c["curves"] for c in curves)]
    fig, axes = plt.subplots(
        len(envs), len(names), figsize=(4.6 * len(names), 3.0 * len(envs)), squeeze=False
    )
    for r, env in enumerate(envs):
        for c, name in enumerate(names):
            ax = axes[r][c]
            for i, entry in enumerate(x for x in curves if x["env_id"] == env):
                curve = entry["curves"].get(name)
                if curve is None:
                    continue
                x, mean = np.asarray(curve["iterations"]), np.asarray(curve["mean"])
                color = f"C{i}"
                ax.plot(
                    x,
                    mean,
                    color=color,
                    linewidth=1.3,
                    label=f"{entry['label']} (n={entry['runs']})",
                )
                low = np.array([np.nan if v is None else v for v in curve["lower"]], dtype=float)
                high = np.array([np.nan if v is None else v for v in curve["upper"]], dtype=float)
                ax.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
            ax.set_title(f"{env}: {METRICS[name]}", fontsize=8)
            ax.set_xlabel("training iteration")
            ax.xaxis.set_major_locator(MaxNLocator(6, integer=True))
            if c == 0:
                ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def learning_curves_markdown(curves: list[dict[str, Any]]) -> list[str]:
    """The last iteration's cell per env and method: mean [95 % interval] (n)."""
    lines = [
        "| Env | method | runs | last iteration | undisturbed return | worst-k mean |",
        "|---|---|---|---|---|---|",
    ]
    for entry in curves:
        cells = []
        last = None
        for metric in METRICS:
            curve = entry["curves"].get(metric)
            if not curve or not curve["iterations"]:
                cells.append("-")
                continue
            last = curve["iterations"][-1]
            cells.append(
                _fmt(curve["mean"][-1], curve["lower"][-1], curve["upper"][-1], curve["n"][-1])
            )
        head = f"| {entry['env_id']} | {entry['label']} | {entry['runs']} | {last} |"
        lines.append(f"{head} {' | '.join(cells)} |")
    return lines


def _fmt(mean: float, lower: float | None, upper: float | None, n: int) -> str:
    if lower is None or upper is None:
        return f"{mean:.1f} (n = {n})"
    return f"{mean:.1f} [{lower:.1f}, {upper:.1f}] (n = {n})"
