"""R-hat on a real train's state, with expected_length as it is and as it was before its
rounding fix, beside the returns of the episodes that ended in the same windows.

    python benchmarks/rhat_checkpoint.py CHECKPOINT [--windows N]

It loads a training checkpoint (not a slimmed one: it needs the herd's and the agent
alone's hazard priors), collects N agent-phase windows as the trainer does (every herd
member's envs, and the agent alone's where the run tracks it; no update), and prints per
window each member's R-hat both ways, the mean return of the episodes that ended in its
envs, and the rank correlation and worst-k agreement of the two rankings. The fix
(worker/rl/estimators.py, expected_length): a bin's (1 - (1 - h)^s) / h cancelled to 0
for hazards below about 1e-13, which a long train's decayed prior leaves wherever falls
stopped long ago. docs/rl-core.md has the figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from worker.rl.estimators import HazardPrior
from worker.rl.trajectories import Rollout

ROOT = Path(__file__).resolve().parent.parent


def bin_survival_before_fix(h: float, steps: int) -> tuple[float, float]:
    """worker/rl/estimators.bin_survival as it was (kept here to measure the fix)."""
    stay = (1.0 - h) ** steps
    return (1.0 - stay) / h, stay


def both_ways(
    rollout: Rollout, cols: list[np.ndarray], horizon: int, prior: HazardPrior
) -> tuple[list[float], list[float]]:
    """Each group's R-hat with the fixed and the pre-fix expected_length (the prior has
    already taken this window)."""
    from worker.rl import estimators

    now = [estimators.estimate_return(rollout, ix, horizon, prior) for ix in cols]
    fixed = estimators.bin_survival
    estimators.bin_survival = bin_survival_before_fix
    try:
        before = [estimators.estimate_return(rollout, ix, horizon, prior) for ix in cols]
    finally:
        estimators.bin_survival = fixed
    return now, before


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--windows", type=int, default=6, help="agent-phase windows to collect")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from worker.rl.herd import rank_correlation, select_worst_k
    from worker.rl.trainer import HerdTrainer

    trainer = HerdTrainer.from_checkpoint(args.checkpoint, num_procs=1)
    c, m = trainer.config, trainer.m
    print(f"{c.method} on {c.env_id}, iteration {trainer.iteration}, m = {m}, k = {c.k}")
    rhos: list[float] = []
    ratios_now: list[float] = []
    ratios_before: list[float] = []
    same = 0
    for w in range(args.windows):
        groups = trainer._agent_phase_groups()
        req = trainer._request(groups, c.batch_size if m == 0 else c.estimation_steps)
        rollout = trainer._collect(req, {"collect": 0.0})
        cols = [trainer._columns(req, trainer.group_envs(g)) for g in groups]
        if m:
            trainer._estimates(rollout, cols[:m])  # the herd prior takes the window
        if groups[-1] == m:
            trainer._alone_estimate(rollout, cols[-1])  # and the agent alone's
        priors = [trainer.herd_prior if g < m else trainer.alone_prior for g in groups]
        now, before = [], []
        for ix, prior in zip(cols, priors, strict=True):
            fixed_est, old_est = both_ways(rollout, [ix], c.horizon, prior)
            now += fixed_est
            before += old_est
        ended = [[r for e in ix for r in rollout.episode_returns[int(e)]] for ix in cols]
        for i in range(len(groups)):
            if ended[i]:
                ratios_now.append(now[i] / np.mean(ended[i]))
                ratios_before.append(before[i] / np.mean(ended[i]))
        names = [f"adv {g}" if g < m else "alone" for g in groups]
        print(f"window {w}:")
        for name, a, b, e in zip(names, now, before, ended, strict=True):
            done = f"{np.mean(e):.0f} ({len(e)})" if e else "-"
            print(f"  {name:7s} R-hat {a:7.0f}  before the fix {b:7.0f}  ended episodes {done}")
        if m > 1:
            rho = rank_correlation(before[:m], now[:m])
            assert rho is not None
            rhos.append(rho)
            same += set(select_worst_k(before[:m], c.k)) == set(select_worst_k(now[:m], c.k))
            print(f"  herd ranking, before vs after the fix: rho {rho:.3f}")
    print(
        f"R-hat / mean return of the ended episodes: {np.mean(ratios_now):.3f} now, "
        f"{np.mean(ratios_before):.3f} before the fix (n = {len(ratios_now)} groups)"
    )
    if rhos:
        print(
            f"herd ranking before vs after: mean rho {np.mean(rhos):.3f}, the same worst-k "
            f"in {same} of {len(rhos)} windows"
        )
    trainer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
