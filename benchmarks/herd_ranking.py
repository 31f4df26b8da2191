"""How far a herd's ranking rises above its own estimation noise, over a train so far.

    python benchmarks/herd_ranking.py RUN_DIR [RUN_DIR ...]

For each run directory (its metrics.jsonl, finished or not: a carried train in progress
counts too), the means over its iterations of the herd diagnostics the trainer logs
(docs/rl-core.md: rank correlation between the two phases' rankings, same worst-k, members
near the minimum, spread), and of the noise ratio (worker/rl/report.py, herd_noise_ratio):
the mean jackknife standard error of a member's R-hat over the standard deviation of
R-hat across the herd. A ratio near 1 means the members differ by about as much as one
estimate's noise, so the worst-k is drawn by noise as much as by the adversaries. The
report has the same table for finished runs; this one reads trains in progress too.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.report import SUMMARIES, read_metrics, run_diagnostics


def summarize(run_dir: Path) -> dict[str, Any]:
    """The run's iterations and, per diagnostic of the report (report.run_diagnostics),
    its mean over the iterations that have it (None: none has)."""
    records = read_metrics(run_dir)
    diagnostics = run_diagnostics(records) or {}
    out: dict[str, Any] = {"run": str(run_dir), "iterations": len(records)}
    for name in SUMMARIES:
        kept = [float(v) for v in diagnostics.get(name, []) if v is not None]
        out[name] = float(np.mean(kept)) if kept else None
    return out


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR")
    args = p.parse_args(argv)
    names = SUMMARIES
    print("| run | iterations | " + " | ".join(n.replace("_", " ") for n in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for run in args.runs:
        s = summarize(Path(run))
        print(f"| {run} | {s['iterations']} | " + " | ".join(_fmt(s[n]) for n in names) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
