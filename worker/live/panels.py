"""The live view's GUI panels: herd ranking, curves over iterations, rollout frames."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from viser import uplot

PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"]


def _num(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else math.nan


def ranking_markdown(metrics: dict[str, Any]) -> str:
    """The herd sorted by estimated return (lowest, the strongest adversary, first)."""
    returns = [_num(r) for r in metrics.get("adversary_returns") or []]
    worst = set(metrics.get("worst_k") or [])
    lines = [
        f"**Herd ranking**, iteration {metrics.get('iteration', 0)} "
        f"({len(returns)} adversaries, ★ = worst-k)",
        "",
        "| rank | adversary | est. return | worst-k |",
        "|---:|---:|---:|:---:|",
    ]
    order = sorted(range(len(returns)), key=lambda i: (math.isnan(returns[i]), returns[i]))
    for rank, i in enumerate(order, start=1):
        mark = "★" if i in worst else ""
        lines.append(f"| {rank} | adversary {i} | {returns[i]:.2f} | {mark} |")
    if not returns:
        lines.append("| - | no adversaries | - | |")
    return "\n".join(lines)


class Curves:
    """Per-iteration history for the uPlot chart: undisturbed, worst-k mean, every adversary."""

    def __init__(self, m: int) -> None:
        self.m = m
        self.rows: list[list[float]] = []

    def series(self) -> tuple[uplot.Series, ...]:
        names = ["undisturbed", "worst-k mean"] + [f"adversary {i}" for i in range(self.m)]
        colors = ["#000000", "#d62728"] + [PALETTE[i % len(PALETTE)] for i in range(self.m)]
        widths = [2.5, 2.5] + [1.0] * self.m
        rest = [
            uplot.Series(label=n, stroke=c, width=w)
            for n, c, w in zip(names, colors, widths, strict=True)
        ]
        return (uplot.Series(label="iteration"), *rest)

    def add(self, metrics: dict[str, Any]) -> None:
        returns = list(metrics.get("adversary_returns") or [])[: self.m]
        returns += [math.nan] * (self.m - len(returns))
        row = [_num(metrics.get("iteration")), _num(metrics.get("undisturbed_return"))]
        self.rows.append(row + [_num(metrics.get("worst_k_mean"))] + [_num(r) for r in returns])

    def data(self) -> tuple[np.ndarray, ...]:
        if not self.rows:
            return tuple(np.zeros(0) for _ in range(self.m + 3))
        table = np.asarray(self.rows, dtype=np.float64)
        return tuple(table[:, j].copy() for j in range(table.shape[1]))
