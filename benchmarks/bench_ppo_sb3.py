"""Our PPO (`--method none --optimizer ppo`) against Stable-Baselines3's PPO at SB3's defaults.

    .venv/bin/python benchmarks/bench_ppo_sb3.py --reps 3 --json docs/learning/ppo_sb3.json

Hopper-v5, 20,480 steps per run (10 collections of 2,048 on 1 env, 64 x 64,
minibatch 64, 10 epochs, lr 3e-4; `worker/rl/bench_ppo.py` has the settings),
1 torch thread, each run a fresh spawned process. Runs alternate (ours seed 0,
SB3 seed 0, ours seed 1, ...), so both see the same load; the machine's load
average is printed before and after. Reports steps/s of each run (building the
trainer or model and training, imports apart), ours over SB3's per pair, and
the learning curves: per collection, each side's mean return over seeds with a
95 % t interval and the difference with Welch's interval and p. SB3 is used
only if installed (`pip install -e '.[interop]'`); nothing is installed here.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl import bench_ppo


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def _interval(d: dict[str, Any] | None) -> str:
    if d is None:
        return "-"
    if d.get("lower") is None:
        return f"{d['mean']:.0f}"
    return f"{d['mean']:.0f} [{d['lower']:.0f}, {d['upper']:.0f}]"


def print_runs(runs: list[dict[str, Any]]) -> None:
    print("run          seed  import_s  train_s  steps/s  (ours: collect_s, update_s)")
    for r in runs:
        parts = f"  {r['collect_s']:.2f}, {r['update_s']:.2f}" if r["who"] == "ours" else ""
        print(
            f"{r['who']:<12} {r['seed']:>4}  {r['import_s']:>8.2f}  {r['train_s']:>7.2f}"
            f"  {r['steps_per_s']:>7.0f}{parts}"
        )


def print_curves(rows: list[dict[str, Any]]) -> None:
    print(
        "collection  steps   ours (95 % t)      SB3 (95 % t)       "
        "ours - SB3 (Welch 95 %)  p     p (Holm)"
    )
    for row in rows:
        diff = row.get("diff")
        tail = "-"
        if diff is not None:
            verdict = "significant" if row["significant"] else "not significant"
            diff_s = f"{diff['mean']:+.0f} [{diff['lower']:+.0f}, {diff['upper']:+.0f}]"
            tail = f"{diff_s:<24} {diff['p']:.3f} {diff['p_holm']:.3f} {verdict}"
        print(
            f"{row['collection']:>10}  {row['steps']:>5}   {_interval(row['ours']):<18} "
            f"{_interval(row['sb3']):<18} {tail}"
        )


def print_mean_return(summary: dict[str, Any] | None) -> None:
    if summary is None:
        return
    d = summary["diff"]
    verdict = "significant" if d["p"] < 0.05 else "not significant"
    print(
        f"mean return over the curve, per seed: ours {np.round(summary['ours'], 1).tolist()}, "
        f"SB3 {np.round(summary['sb3'], 1).tolist()}; ours - SB3 {d['mean']:+.1f} "
        f"[{d['lower']:+.1f}, {d['upper']:+.1f}], p {d['p']:.3f} ({verdict})"
    )


def profile_ours(steps: int) -> None:
    """One of our runs under cProfile in this process: where its time goes."""
    prof = cProfile.Profile()
    prof.enable()
    bench_ppo.run_ours(0, steps)
    prof.disable()
    stats = pstats.Stats(prof)
    stats.sort_stats("cumulative").print_stats("worker/rl", 25)
    stats.sort_stats("tottime").print_stats(12)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--reps", type=int, default=3, help="pairs of runs (seeds 0 .. reps-1)")
    p.add_argument("--steps", type=int, default=bench_ppo.STEPS, help="env steps per run")
    p.add_argument("--no-sb3", action="store_true", help="our runs only")
    p.add_argument(
        "--raw-obs",
        action="store_true",
        help="also our runs on raw observations (SB3's default: no normalizer)",
    )
    p.add_argument("--profile", action="store_true", help="then profile one of our runs")
    p.add_argument("--json", type=Path, help="write runs, figures and curves here")
    args = p.parse_args(argv)
    with_sb3 = not args.no_sb3 and bench_ppo.sb3_installed()
    if not args.no_sb3 and not with_sb3:
        print("stable-baselines3 is not installed: our runs only (pip install -e '.[interop]')")
    load_before = _load()
    print("before:", load_before, flush=True)
    runs = bench_ppo.interleaved(args.reps, args.steps, sb3=with_sb3, raw_obs=args.raw_obs)
    load_after = _load()
    print("after: ", load_after)
    print_runs(runs)
    figures = bench_ppo.throughput(runs)
    print(json.dumps({k: round(v, 3) for k, v in figures.items()}))
    out: dict[str, Any] = {"load_before": load_before, "load_after": load_after}
    out |= {"figures": figures, "runs": runs}
    for name in ["ours", *(["ours-raw-obs"] if args.raw_obs else [])]:
        if not with_sb3:
            break
        print(f"learning curves, {name} against SB3 (mean return of the episodes ended):")
        out[f"curves_{name}"] = curves = bench_ppo.compare_curves(runs, name)
        out[f"mean_return_{name}"] = summary = bench_ppo.compare_mean_return(runs, name)
        print_curves(curves)
        print_mean_return(summary)
    if args.json:
        out["settings"] = bench_ppo.SB3_DEFAULTS
        args.json.write_text(json.dumps(out, indent=1))
    if args.profile:
        profile_ours(args.steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
