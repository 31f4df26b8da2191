"""The herd's R-hat spread when every adversary is powerless (`max_force = 0`).

    .venv/bin/python benchmarks/bench_herd_spread.py [--iterations 60] [--last 12] [--json]

With no force, every member of the herd leaves the agent alone, so every
true R(theta, phi_i) is the same and any spread of the estimates is sampling
noise. A 10-member ROLAH herd (64 x 64 nets, batch 4,000, adversary batch
1,000, Hopper-v5) trains for `--iterations`; over the last `--last`
iterations the script prints, per phase, the herd's coefficient of
variation (std / mean over members), min / max, and the ratio of the std to
the members' mean jackknife standard error (about 1: the estimates agree
within the noise of the episodes they contain; well above 1: the estimator
adds spread of its own), and the CV that a member's mean return would have
from the whole episodes its window holds (`episode_noise_cv`: the noise of
the episodes themselves, whatever the estimator). The same rollouts are also
scored with the estimator this project used before (`renewal_ratio`).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from worker.rl.config import TrainConfig
from worker.rl.estimators import renewal_ratio
from worker.rl.trainer import HerdTrainer
from worker.rl.trajectories import Rollout


class RecordingTrainer(HerdTrainer):
    """A trainer that also keeps, per collection, the old estimator's values and the errors."""

    def __init__(self, config: TrainConfig) -> None:
        super().__init__(config)
        self.records: list[dict[str, Any]] = []

    def _estimates(
        self, rollout: Rollout, cols: list[np.ndarray]
    ) -> tuple[list[float], list[float | None]]:
        values, errors = super()._estimates(rollout, cols)
        old = [renewal_ratio(rollout, ix, self.config.horizon) for ix in cols]
        record = {"iteration": self.iteration + 1, "new": values, "old": old, "se": errors}
        record["episode_noise_cv"] = episode_noise_cv(rollout, cols)
        self.records.append(record)
        return values, errors


def episode_noise_cv(rollout: Rollout, cols: list[np.ndarray]) -> float | None:
    """The CV a member's mean return would have from the episodes its window holds.

    Whole episodes that ended in the window (every member is the same at zero
    force, so they are pooled) give std(G) / mean(G) and the mean length L; a
    member's window of n steps holds about n / L episodes' worth of data, so
    the mean of that many episodes has CV std(G) / (mean(G) sqrt(n / L)).
    """
    envs = np.concatenate(cols)
    returns = np.array(rollout.completed_returns(envs))
    lengths = np.array([n for e in envs for n in rollout.episode_lengths[int(e)]])
    if len(returns) < 2 or returns.mean() <= 0 or rollout.rewards is None:
        return None
    steps = rollout.rewards.shape[0] * len(cols[0])
    return float(returns.std(ddof=1) / returns.mean() / np.sqrt(steps / lengths.mean()))


def spread(values: list[float]) -> dict[str, float]:
    v = np.asarray(values)
    return {"cv": float(v.std() / v.mean()), "min_over_max": float(v.min() / v.max())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--last", type=int, default=12, help="iterations summarised, from the end")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-procs", type=int, default=0, help="rollout processes; 0: one per core")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    config = TrainConfig(
        method="rolah",
        herd_size=10,
        worst_k=3,
        iterations=args.iterations,
        batch_size=4000,
        adversary_batch_size=1000,
        hidden_sizes=(64, 64),
        max_force=0.0,
        seed=args.seed,
        num_procs=args.num_procs,
    )
    trainer = RecordingTrainer(config)
    try:
        for _ in range(args.iterations):
            trainer.run_iteration()
    finally:
        trainer.close()
    records = trainer.records
    first = args.iterations - args.last + 1
    rows = []
    for phase, offset in (("adversary phase", 0), ("agent phase", 1)):
        chosen = [r for r in records[offset::2] if r["iteration"] >= first]
        row: dict[str, Any] = {"phase": phase, "collections": len(chosen)}
        for name in ("new", "old"):
            stats = [spread(r[name]) for r in chosen]
            row[name] = {k: float(np.mean([s[k] for s in stats])) for k in ("cv", "min_over_max")}
            row[name]["cv_range"] = [min(s["cv"] for s in stats), max(s["cv"] for s in stats)]
        ratio = [np.std(r["new"]) / np.mean([e for e in r["se"] if e is not None]) for r in chosen]
        row["new"]["std_over_se"] = float(np.mean(ratio))
        noise = [r["episode_noise_cv"] for r in chosen if r["episode_noise_cv"] is not None]
        row["episode_noise_cv"] = float(np.mean(noise)) if noise else None
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"max_force 0, 10 members, iterations {first}-{args.iterations}")
    for row in rows:
        n, o = row["new"], row["old"]
        n_lo, n_hi = n["cv_range"]
        o_lo, o_hi = o["cv_range"]
        print(
            f"{row['phase']:16s} new: cv {n['cv']:.3f} ({n_lo:.3f}-{n_hi:.3f})"
            f" min/max {n['min_over_max']:.2f} std/se {n['std_over_se']:.2f}"
            f"   old: cv {o['cv']:.3f} ({o_lo:.3f}-{o_hi:.3f})"
            f" min/max {o['min_over_max']:.2f}"
            f"   episodes' own cv {row['episode_noise_cv'] or float('nan'):.3f}"
        )


if __name__ == "__main__":
    main()
