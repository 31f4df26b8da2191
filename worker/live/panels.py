"""The live view's GUI panels: herd ranking, herd diagnostics, curves over iterations."""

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


def _fmt(value: Any, digits: int = 3) -> str:
    v = _num(value)
    return "-" if math.isnan(v) else f"{v:.{digits}f}"


def diagnostics_markdown(metrics: dict[str, Any]) -> str:
    """The herd's diagnostics of one iteration (metrics["herd"], worker/rl/herd.py
    herd_diagnostics): spread, near_min of m, rank correlation, same worst-k; then the
    adversary setting and where the agent's batch came from."""
    herd = metrics.get("herd") or {}
    m = len(metrics.get("adversary_returns") or [])
    lines = [f"**Herd diagnostics**, iteration {metrics.get('iteration', 0)}", ""]
    if not herd:
        lines.append("no herd diagnostics this iteration (no herd)")
    else:
        eps = herd.get("near_min_epsilon")
        within = f"within {eps * 100:g} % of the min" if isinstance(eps, int | float) else "near"
        same = herd.get("same_worst_k")
        overlap = herd.get("worst_k_overlap")
        if same is None:
            same_text = "- (one ranking)"
        else:
            same_text = ("yes" if same else "no") + f" (overlap {_fmt(overlap, 2)})"
        rho = herd.get("rank_correlation")
        near = herd.get("near_min")
        lines += [
            "| diagnostic | value |",
            "|---|---:|",
            f"| spread (coefficient of variation of R-hat) | {_fmt(herd.get('spread'))} |",
            f"| near_min ({within}) | {'-' if near is None else near} of {m} |",
            "| rank correlation (adversary vs agent phase) | "
            + ("- (one ranking)" if rho is None else _fmt(rho))
            + " |",
            f"| same worst-k in both phases | {same_text} |",
        ]
    adversary = metrics.get("adversary")
    if isinstance(adversary, dict):
        bodies = ", ".join(adversary.get("bodies") or [])
        b = _num(adversary.get("force_bound"))
        bound = "-" if math.isnan(b) else f"{b:g}"
        lines += ["", f"adversary: {adversary.get('preset')} ({bodies}, {bound} N per axis)"]
    if metrics.get("agent_batch"):
        lines.append(f"agent batch: {metrics['agent_batch']}")
    return "\n".join(lines)


class DiagnosticCurves:
    """Per-iteration history of the herd's diagnostics for a second uPlot chart: spread,
    near_min / m (the fraction of the herd near the minimum) and the rank correlation."""

    NAMES = ("spread", "near_min / m", "rank correlation")

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def series(self) -> tuple[uplot.Series, ...]:
        colors = ["#1f77b4", "#d62728", "#2ca02c"]
        rest = [
            uplot.Series(label=n, stroke=c, width=1.5)
            for n, c in zip(self.NAMES, colors, strict=True)
        ]
        return (uplot.Series(label="iteration"), *rest)

    def add(self, metrics: dict[str, Any]) -> None:
        herd = metrics.get("herd") or {}
        m = len(metrics.get("adversary_returns") or [])
        near = _num(herd.get("near_min"))
        fraction = near / m if m else math.nan
        row = [_num(metrics.get("iteration")), _num(herd.get("spread")), fraction]
        self.rows.append(row + [_num(herd.get("rank_correlation"))])

    def data(self) -> tuple[np.ndarray, ...]:
        if not self.rows:
            return tuple(np.zeros(0) for _ in range(len(self.NAMES) + 1))
        table = np.asarray(self.rows, dtype=np.float64)
        return tuple(table[:, j].copy() for j in range(table.shape[1]))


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
