"""Time a mass x friction grid evaluated as one batched collection against cell by cell.

batched:  every cell x episode is one env of ONE CollectRequest (what `rolah evaluate`
          does): the agent's forward runs once per step on all envs.
one-by-one: one CollectRequest per cell (its `episodes` envs), cells in sequence.

Both run in the same process on the same engine, agent and seeds, so they
produce the same returns (checked); the script prints both wall times and
their ratio.

    .venv/bin/python benchmarks/bench_grid.py [--grid mass=0.5:1.5:11,friction=0.5:1.5:11]
        [--episodes 5] [--checkpoint PATH] [--num-procs 1] [--order batched-first]

Without --checkpoint the agent is an untrained policy with the paper's 3 x 256 layers.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from worker.rl.checkpoint import Agent, build_policy, load_agent
from worker.rl.config import TrainConfig
from worker.rl.eval_spec import DEFAULT_GRID, EvalSpec, Grid, parse_grid
from worker.rl.evaluation import Evaluator, grid_physics
from worker.rl.networks import RunningNormalizer
from worker.rl.rollout import NO_ADVERSARY


def make_agent(checkpoint: str | None, env_id: str) -> Agent:
    if checkpoint:
        return load_agent(checkpoint)
    config = TrainConfig(env_id=env_id)
    torch.manual_seed(0)
    policy = build_policy(config)
    return Agent(policy, RunningNormalizer(policy.obs_dim), config, 0)


def batched(ev: Evaluator, grid: Grid) -> np.ndarray:
    physics = grid_physics(grid, ev.spec.episodes)
    return ev.episodes(np.full(len(physics), NO_ADVERSARY), physics=physics)


def one_by_one(ev: Evaluator, grid: Grid) -> np.ndarray:
    e = ev.spec.episodes
    physics = grid_physics(grid, e)
    parts = [
        ev.episodes(np.full(e, NO_ADVERSARY), physics=physics[i : i + e])
        for i in range(0, len(physics), e)
    ]
    return np.concatenate(parts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--grid", default=DEFAULT_GRID)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--num-procs", type=int, default=1)
    p.add_argument(
        "--order", choices=("batched-first", "one-by-one-first"), default="batched-first"
    )
    args = p.parse_args()
    grid = parse_grid(args.grid)
    assert grid is not None, "a grid is needed"
    agent = make_agent(args.checkpoint, args.env)
    spec = EvalSpec.from_dict({"episodes": args.episodes, "num_procs": args.num_procs})
    ev = Evaluator(agent, spec)
    print(
        f"{agent.config.env_id}, agent {agent.config.hidden_sizes}, grid {grid.shape[1]} mass x "
        f"{grid.shape[0]} friction, {args.episodes} episodes/cell, num_procs={args.num_procs}"
    )
    runs = [("batched", batched), ("one-by-one", one_by_one)]
    if args.order == "one-by-one-first":
        runs.reverse()
    times, returns = {}, {}
    try:
        for name, fn in runs:
            t = time.perf_counter()
            returns[name] = fn(ev, grid)
            times[name] = time.perf_counter() - t
    finally:
        ev.close()
    same = np.array_equal(returns["batched"], returns["one-by-one"])
    for name in ("batched", "one-by-one"):
        n_req = 1 if name == "batched" else grid.n_cells
        print(f"{name:>10}: {times[name]:7.2f} s  ({n_req} collections)")
    print(f"ratio one-by-one / batched: {times['one-by-one'] / times['batched']:.2f}x")
    print(f"identical returns: {same}; mean return {returns['batched'].mean():.1f}")


if __name__ == "__main__":
    main()
