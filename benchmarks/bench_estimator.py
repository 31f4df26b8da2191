"""R-hat against the Monte-Carlo return of whole episodes, before and after the fix.

    .venv/bin/python benchmarks/bench_estimator.py [--windows 100,250,334,500,1000] [--json]

A renewal process stands in for fixed policies: each env plays episodes of
lengths drawn from a fixed law (never falls; falls near step L; a mix of
early falls and full episodes; a constant hazard), one reward per step, cut
at H = 1000. A herd of 10 members x 4 envs runs persistently, as the trainer
runs it, in consecutive windows of N steps per env; each window every
member's R-hat is compared with the true return of a whole episode (Monte
Carlo over 20,000 episodes of the same law). Printed per law and window: the
mean ratio R-hat / R and its 5th and 95th percentiles, for the old estimator
(`renewal_ratio`: window reward / ends, the cut at H counted as an end) and
the new one (`estimate_return`: reward rate x Kaplan-Meier E[L] with the
herd prior). `tests/unit/test_estimators.py` asserts the new one's mean.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

import numpy as np

from worker.rl.estimators import HazardPrior, estimate_return, renewal_ratio, step_ages
from worker.rl.trajectories import Rollout

H = 1000
LengthLaw = Callable[[np.random.Generator], int]

LAWS: dict[str, LengthLaw] = {
    "never falls": lambda r: 10**9,
    "falls near 60": lambda r: max(1, int(r.normal(60, 6))),
    "falls near 300": lambda r: max(1, int(r.normal(300, 30))),
    "mix: 30% fall near 60, else H": lambda r: (
        max(1, int(r.normal(60, 6))) if r.random() < 0.3 else 10**9
    ),
    "constant hazard, mean 300": lambda r: int(r.geometric(1 / 300)),
}


def step_reward(rng: np.random.Generator, age: np.ndarray) -> np.ndarray:
    """Lower reward in an episode's first 50 steps (the start-up of a hop), noise on each."""
    return np.where(age < 50, 1.0, 3.0) + 0.3 * rng.standard_normal(age.shape)


def true_return(law: LengthLaw, rng: np.random.Generator, episodes: int = 20_000) -> float:
    lengths = np.minimum([law(rng) for _ in range(episodes)], H)
    return float(np.mean([np.minimum(L, 50) * 1.0 + max(L - 50, 0) * 3.0 for L in lengths]))


class RenewalEnvs:
    """E persistent envs whose episodes follow `law`; `window(N)` is a training collection."""

    def __init__(self, law: LengthLaw, n_envs: int, rng: np.random.Generator) -> None:
        self.law, self.rng, self.E = law, rng, n_envs
        self.age = np.zeros(n_envs, np.int64)
        self.length = np.zeros(n_envs, np.int64)
        for e in range(n_envs):  # each env at its own phase: burnt in for 0 to 8 H steps
            self.age[e], self.length[e] = self._phase(int(rng.integers(0, 8 * H)))
        self.ep_return = np.where(self.age < 50, self.age, 50 + 3.0 * (self.age - 50))

    def _draw(self) -> int:
        return min(int(self.law(self.rng)), H)

    def _phase(self, steps: int) -> tuple[int, int]:
        """(age, length) of the episode in progress after `steps` steps from a reset."""
        length = self._draw()
        while steps >= length:
            steps -= length
            length = self._draw()
        return steps, length

    def window(self, n_steps: int) -> Rollout:
        T, E = n_steps, self.E
        rewards = np.zeros((T, E))
        terminated = np.zeros((T, E), bool)
        truncated = np.zeros((T, E), bool)
        returns: list[list[float]] = [[] for _ in range(E)]
        lengths: list[list[int]] = [[] for _ in range(E)]
        for t in range(T):
            r = step_reward(self.rng, self.age)
            rewards[t] = r
            self.ep_return += r
            self.age += 1
            terminated[t] = (self.age >= self.length) & (self.length < H)
            truncated[t] = (self.age >= H) & ~terminated[t]
            for e in np.flatnonzero(terminated[t] | truncated[t]):
                returns[e].append(float(self.ep_return[e]))
                lengths[e].append(int(self.age[e]))
                self.age[e], self.ep_return[e], self.length[e] = 0, 0.0, self._draw()
        return Rollout(
            adversary=np.zeros(E, np.int64),
            episode_returns=returns,
            episode_lengths=lengths,
            partial_returns=self.ep_return.copy(),
            partial_lengths=self.age.copy(),
            rewards=rewards,
            terminated=terminated,
            truncated=truncated,
        )


def herd_ratios(
    law: LengthLaw,
    n_steps: int,
    rng: np.random.Generator,
    *,
    members: int = 10,
    envs_per_member: int = 4,
    windows: int = 30,
    burn_in: int = 3,
) -> dict[str, np.ndarray]:
    """R-hat / R over `windows` consecutive collections of a herd, old and new estimators."""
    truth = true_return(law, rng)
    envs = RenewalEnvs(law, members * envs_per_member, rng)
    prior = HazardPrior(H)
    old, new = [], []
    groups = [np.arange(g * envs_per_member, (g + 1) * envs_per_member) for g in range(members)]
    for w in range(windows + burn_in):
        rollout = envs.window(n_steps)
        ages = step_ages(rollout)
        assert rollout.terminated is not None
        prior.observe(ages, rollout.terminated)
        if w < burn_in:
            continue
        for cols in groups:
            new.append(estimate_return(rollout, cols, H, prior, ages[:, cols]) / truth)
            old.append(renewal_ratio(rollout, cols, H) / truth)
    return {"old": np.array(old), "new": np.array(new)}


def summary(ratios: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(ratios.mean()),
        "p5": float(np.percentile(ratios, 5)),
        "p95": float(np.percentile(ratios, 95)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--windows", default="100,250,334,500,1000", help="steps per env per window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args()
    rows: list[dict[str, Any]] = []
    for i, (name, law) in enumerate(LAWS.items()):
        for n in (int(x) for x in args.windows.split(",")):
            # each cell its own stream: a figure does not depend on which others were asked
            r = herd_ratios(law, n, np.random.default_rng([args.seed, i, n]))
            rows.append({"law": name, "window": n, **{k: summary(v) for k, v in r.items()}})
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'law':32s} {'N':>5s}   old mean [p5, p95]     new mean [p5, p95]")
    for row in rows:
        o, n = row["old"], row["new"]
        print(
            f"{row['law']:32s} {row['window']:5d}   {o['mean']:.3f} [{o['p5']:.2f}, {o['p95']:.2f}]"
            f"     {n['mean']:.3f} [{n['p5']:.2f}, {n['p95']:.2f}]"
        )


if __name__ == "__main__":
    main()
