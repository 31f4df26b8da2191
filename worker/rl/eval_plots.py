"""Figures of the evaluation suite: grid heatmaps (Figure 3), histograms (Figure 4), and
the worst adversary's training curves, scores and herd gap; the report's herd gap per
method and the herd's diagnostics over training.

Matplotlib runs on the Agg backend (no display). A heatmap puts the mass
coefficient on x and the friction coefficient on y, red for high normalized
return and blue for low, as the paper's Figure 3; the histogram counts the
grid's cells by normalized return, as Figure 4.
"""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.ticker import MaxNLocator

CMAP = "coolwarm"
DPI = 80


def grid_values(grid: dict[str, Any]) -> np.ndarray:
    """The normalized grid as floats (NaN where undefined), shape (friction, mass)."""
    values = [[np.nan if v is None else v for v in row] for row in grid["normalized"]]
    return np.asarray(values, dtype=np.float64)


def _ticks(values: list[float], max_ticks: int = 6) -> tuple[np.ndarray, list[str]]:
    stride = max(1, int(np.ceil(len(values) / max_ticks)))
    idx = np.arange(0, len(values), stride)
    return idx, [f"{values[i]:g}" for i in idx]


def draw_heatmap(
    ax: Axes,
    values: np.ndarray,
    mass: list[float],
    friction: list[float],
    vmin: float,
    vmax: float,
    annotate: bool = False,
):
    image = ax.imshow(
        values,
        origin="lower",
        cmap=CMAP,
        vmin=vmin,
        vmax=vmax,
        aspect="auto",
        interpolation="nearest",
    )
    xi, xl = _ticks(mass)
    yi, yl = _ticks(friction)
    ax.set_xticks(xi, xl)
    ax.set_yticks(yi, yl)
    ax.set_xlabel("mass coefficient")
    ax.set_ylabel("friction coefficient")
    if annotate:
        size = 7
        for (i, j), v in np.ndenumerate(values):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=size)
    return image


def draw_histogram(ax: Axes, values: np.ndarray, low: float, high: float, color: str = "C0"):
    finite = values[np.isfinite(values)]
    high = high if high > low else low + 1.0
    ax.hist(finite, bins=20, range=(low, high), color=color, edgecolor="white")
    ax.xaxis.set_major_locator(MaxNLocator(5))
    ax.yaxis.set_major_locator(MaxNLocator(5, integer=True))
    ax.set_xlabel("normalized return")
    ax.set_ylabel("cells")


def _limits(arrays: list[np.ndarray]) -> tuple[float, float]:
    finite = np.concatenate([a[np.isfinite(a)].ravel() for a in arrays] + [np.zeros(0)])
    if finite.size == 0:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    return (low, high) if high > low else (low - 0.5, high + 0.5)


def _label(grid: dict[str, Any]) -> str:
    body = grid.get("mass_body")
    norm = f"{grid['normalization']}, ref {grid['reference']:.1f}"
    return f"normalized return ({norm})" + (f", mass of {body}" if body else "")


def grid_heatmap(grid: dict[str, Any], path: str, title: str) -> None:
    values = grid_values(grid)
    vmin, vmax = _limits([values])
    fig, ax = plt.subplots(figsize=(5.0, 4.0))
    small = values.size <= 36
    image = draw_heatmap(ax, values, grid["mass"], grid["friction"], vmin, vmax, small)
    fig.colorbar(image, ax=ax, label=_label(grid))
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def grid_histogram(grid: dict[str, Any], path: str, title: str) -> None:
    values = grid_values(grid)
    low, high = _limits([values])
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    draw_histogram(ax, values, min(low, 0.0), high)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(_label(grid))
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def figure_rows(
    rows: list[tuple[str, list[tuple[str, dict[str, Any]]]]], path: str, kind: str
) -> None:
    """One row per env, one panel per method (Figures 3 and 4); kind: heatmap or histogram.

    rows: [(env_id, [(method label, mean grid dict), ...]), ...]; a row shares its color
    scale (heatmaps) or its x range (histograms).
    """
    n_cols = max(len(panels) for _, panels in rows)
    size = (3.2 * n_cols + (0.8 if kind == "heatmap" else 0.0), 2.7 * len(rows))
    fig, axes = plt.subplots(len(rows), n_cols, figsize=size, squeeze=False, layout="constrained")
    for r, (env_id, panels) in enumerate(rows):
        arrays = [grid_values(g) for _, g in panels]
        low, high = _limits(arrays)
        image = None
        for c, ((label, grid), values) in enumerate(zip(panels, arrays, strict=True)):
            ax = axes[r][c]
            if kind == "heatmap":
                image = draw_heatmap(ax, values, grid["mass"], grid["friction"], low, high)
            else:
                draw_histogram(ax, values, min(low, 0.0), high, color=f"C{c}")
            ax.set_title(f"{env_id}: {label}", fontsize=8)
            if c > 0:
                ax.set_ylabel("")
        for c in range(len(panels), n_cols):
            axes[r][c].axis("off")
        if image is not None:
            fig.colorbar(image, ax=list(axes[r][: len(panels)]), label="normalized return")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def worst_adversary_plot(
    worst: dict[str, Any],
    own_herd: dict[str, Any] | None,
    gap: dict[str, Any] | None,
    path: str,
    title: str,
) -> None:
    """Left: each seed's training curve (raw, thin; smoothed, thick; x where it stopped).
    Right: each seed's score with mean and with sampled actions, the own herd's members,
    and the herd gap between the own herd's worst member and the strongest seed."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.0, 3.8), layout="constrained")
    for s, (raw, smooth) in enumerate(
        zip(worst["training_curves"], worst["smoothed_curves"], strict=True)
    ):
        color = f"C{s % 10}"
        x = np.arange(1, len(raw) + 1)
        left.plot(x, raw, color=color, alpha=0.3, linewidth=0.8)
        left.plot(x, smooth, color=color, linewidth=1.6, label=f"seed {worst['seeds'][s]}")
        if len(raw):
            left.plot(x[-1], smooth[-1], "x", color=color)
    if own_herd is not None:
        left.axhline(own_herd["worst_return"], color="k", linestyle="--", linewidth=1.0)
    left.set_xlabel("worst-adversary iteration")
    left.set_ylabel("agent's return under the adversary (R-hat)")
    rule = worst.get("stop_rule", {})
    left.set_title(
        f"training (x: stopped; window {rule.get('window')}, patience {rule.get('patience')})",
        fontsize=8,
    )
    if len(worst["seeds"]) <= 10:
        left.legend(fontsize=6, ncol=2)
    seeds = np.arange(len(worst["seed_returns"]))
    for key, marker, label in (
        ("deterministic_returns", "o", "mean action"),
        ("stochastic_returns", "^", "sampled action"),
    ):
        if worst.get(key) is not None:
            right.plot(seeds, worst[key], marker, linestyle="", label=f"seed, {label}")
    right.plot(seeds, worst["seed_returns"], "k_", markersize=14, label="seed score (lower)")
    right.axhline(worst["worst_return"], color="C3", linewidth=1.0, label="strongest seed")
    ticks = [str(v) for v in worst["seeds"]]
    if own_herd is not None:
        x0 = len(seeds) + 1
        members = np.asarray(own_herd["members"])
        right.plot(np.full(len(members), x0), members, "s", color="C7", label="own herd members")
        right.axhline(own_herd["worst_return"], color="k", linestyle="--", label="own herd's worst")
        right.set_xticks([*seeds, x0], [*ticks, "herd"])
    else:
        right.set_xticks(seeds, ticks)
    right.set_xlabel("worst-adversary seed")
    right.set_ylabel("return")
    heading = "scores"
    if gap is not None and gap.get("value") is not None:
        heading += f"; herd gap {gap['value']:.1f}"
        if gap.get("normalized") is not None:
            heading += f" ({gap['normalized']:.3f} normalized)"
    elif gap is not None and gap.get("reason"):
        heading += f"; no herd gap: {gap['reason']}"[:90]
    right.set_title(heading, fontsize=8)
    right.legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def herd_gap_figure(gap: dict[str, Any], path: str) -> None:
    """One panel per env: each method's runs' herd gaps (dots), their mean and 95 % interval
    over seeds (bar), zero dashed. `gap` is report.build_herd_gap's; a panel is normalized
    where every one of its cells is, raw otherwise."""
    rows = [r for r in gap["rows"] if any(c is not None for c in r["cells"].values())]
    fig, axes = plt.subplots(
        1, len(rows), figsize=(1.2 + 1.3 * len(gap["columns"]) * len(rows), 3.4), squeeze=False
    )
    for ax, row in zip(axes[0], rows, strict=True):
        present = [(c, cell) for c, cell in row["cells"].items() if cell is not None]
        kinds = {cell["of"] for _, cell in present}
        for x, (_, cell) in enumerate(present):
            values = np.asarray(cell["values"] if kinds == {"normalized"} else _raw_values(cell))
            mean, lower, upper = _cell_interval(cell, raw=kinds != {"normalized"})
            ax.plot(np.full(len(values), x), values, "o", color=f"C{x}", alpha=0.5)
            if lower is not None and upper is not None:
                ax.errorbar(
                    x, mean, yerr=[[mean - lower], [upper - mean]], fmt="_", color="k", capsize=6
                )
            else:
                ax.plot(x, mean, "_", color="k", markersize=14)
        ax.axhline(0.0, color="k", linestyle="--", linewidth=0.8)
        labels = [gap["labels"][gap["columns"].index(c)] for c, _ in present]
        ax.set_xticks(range(len(present)), labels, rotation=20, fontsize=7, ha="right")
        ax.set_xlim(-0.6, len(present) - 0.4)
        unit = "normalized" if kinds == {"normalized"} else "raw return"
        ax.set_ylabel(f"herd gap ({unit})")
        ax.set_title(f"{row['env_id']}: own herd's min - fresh worst", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def gap_curve_figure(curve: dict[str, Any], path: str) -> None:
    """One panel per env: each method's herd gap against the iteration of the checkpoint
    (mean over seeds, a band where there is an interval, each run's value a dot), zero
    dashed. `curve` is worker/rl/gap_curve.py's build_gap_curve; normalized values only
    (a raw-only cell is left out of the figure, not of the table)."""
    rows = [r for r in curve["rows"] if r["iterations"]]
    fig, axes = plt.subplots(1, len(rows), figsize=(0.8 + 4.2 * len(rows), 3.4), squeeze=False)
    for ax, row in zip(axes[0], rows, strict=True):
        for k, c in enumerate(curve["columns"]):
            at = [(int(i), cell) for i, cell in row["cells"][c].items() if cell is not None]
            at = [(i, cell) for i, cell in at if cell["of"] == "normalized"]
            if not at:
                continue
            xs = [i for i, _ in at]
            ax.plot(
                xs,
                [cell["mean"] for _, cell in at],
                "-o",
                color=f"C{k}",
                markersize=3,
                label=curve["labels"][k],
            )
            for i, cell in at:
                ax.plot([i] * len(cell["values"]), cell["values"], ".", color=f"C{k}", alpha=0.4)
            band = [(i, cell) for i, cell in at if cell["lower"] is not None]
            if band:
                ax.fill_between(
                    [i for i, _ in band],
                    [cell["lower"] for _, cell in band],
                    [cell["upper"] for _, cell in band],
                    color=f"C{k}",
                    alpha=0.15,
                )
        ax.axhline(0.0, color="k", linestyle="--", linewidth=0.8)
        ax.set_xlabel("iteration of the checkpoint")
        ax.set_ylabel("herd gap (normalized)")
        ax.set_title(
            f"{row['env_id']}: herd gap over training, {_adversaries(curve['seeds'])} a point",
            fontsize=8,
        )
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _adversaries(n: int) -> str:
    return f"{n} fresh adversar{'y' if n == 1 else 'ies'}"


def _raw_values(cell: dict[str, Any]) -> list[float]:
    return list(cell["values"] if cell["of"] == "raw" else cell["raw_values"])


def _cell_interval(cell: dict[str, Any], raw: bool) -> tuple[float, float | None, float | None]:
    if raw and cell["of"] == "normalized":
        r = cell["raw"]
        return r["mean"], r["lower"], r["upper"]
    return cell["mean"], cell["lower"], cell["upper"]


DIAGNOSTIC_LABELS = {
    "spread": "spread: std / |mean| of R-hat",
    "near_min": "near_min: members within eps of min",
    "rank_correlation": "rank correlation (Spearman)",
}


def herd_diagnostics_figure(diagnostics: list[dict[str, Any]], path: str) -> None:
    """One row per env, one panel per diagnostic (spread, near_min, rank correlation) over
    training iterations: per method the mean over its runs (seeds) at each iteration, the
    band the seeds' range (min to max). `diagnostics` is report.build_herd_diagnostics'."""
    envs = list(dict.fromkeys(d["env_id"] for d in diagnostics))
    names = list(DIAGNOSTIC_LABELS)
    fig, axes = plt.subplots(
        len(envs), len(names), figsize=(4.0 * len(names), 2.9 * len(envs)), squeeze=False
    )
    for r, env in enumerate(envs):
        methods = [d for d in diagnostics if d["env_id"] == env]
        for c, name in enumerate(names):
            ax = axes[r][c]
            for i, d in enumerate(methods):
                x, mean, low, high = seed_band(d["runs"], name)
                if x.size == 0:
                    continue
                color = f"C{i}"
                m = ", ".join(str(v) for v in d["m"])
                label = f"{d['label']} (n={len(d['runs'])}, m={m})"
                ax.plot(x, mean, color=color, linewidth=1.4, label=label)
                if len(d["runs"]) > 1:
                    ax.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
            ax.set_title(f"{env}: {DIAGNOSTIC_LABELS[name]}", fontsize=8)
            ax.set_xlabel("training iteration")
            ax.xaxis.set_major_locator(MaxNLocator(6, integer=True))
            if name == "near_min":
                ax.yaxis.set_major_locator(MaxNLocator(6, integer=True))
            if c == 0:
                ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def seed_band(
    runs: list[dict[str, Any]], name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Iterations where some run has `name`, the mean over the runs that have it, and the
    runs' min and max there (NaN-aware: a run without a value there does not count)."""
    iterations = sorted({i for run in runs for i in run["iterations"]})
    if not iterations:
        empty = np.zeros(0)
        return empty, empty, empty, empty
    index = {it: j for j, it in enumerate(iterations)}
    table = np.full((len(runs), len(iterations)), np.nan)
    for k, run in enumerate(runs):
        for it, v in zip(run["iterations"], run[name], strict=True):
            if v is not None:
                table[k, index[it]] = v
    keep = np.isfinite(table).any(axis=0)
    table = table[:, keep]
    x = np.asarray(iterations, dtype=np.float64)[keep]
    if x.size == 0:
        return x, x, x, x
    return x, np.nanmean(table, axis=0), np.nanmin(table, axis=0), np.nanmax(table, axis=0)
