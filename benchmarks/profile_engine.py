"""Where one rollout process's time goes: MuJoCo, the policies' forward passes, the rest.

The engine's layout of `rolah bench` (the agent and a 10-adversary herd of 3 x 256
policies, 4 envs per adversary) collected by one process, once plain (the total) and once
under cProfile (the time inside mj_step and inside the forward passes' torch calls, C
calls that cProfile does not slow down). Every env step
costs its physics (mj_step, frame_skip substeps) plus its share of the batched forward
passes (the agent's and the herd's); the physics alone is what `physics_steps_per_s`
measures. So on the same cores the engine cannot beat

    engine / physics <= physics time / (physics + forwards + the rest)

whatever the split over processes, and even with no loop overhead at all
physics / (physics + forwards); the script prints both. Not a test.

    .venv/bin/python benchmarks/profile_engine.py --steps 500
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from worker.rl.bench import _policies
from worker.rl.networks import RunningNormalizer
from worker.rl.rollout import CollectRequest, HerdWeights, RolloutEngine

FORWARD = ("addmm", "baddbmm", "bmm", "tanh", "linear", "matmul")
"""The torch calls of the policies' forward passes (worker/rl/stepping.py)."""


def profile(env_id: str, steps: int, envs_per_adversary: int) -> dict[str, float]:
    torch.set_num_threads(1)
    agent, herd = _policies(env_id, 10)
    weights = HerdWeights.pack(RunningNormalizer(agent.obs_dim), agent, herd)
    adversary = np.repeat(np.arange(10), envs_per_adversary)
    n = len(adversary)
    with RolloutEngine(env_id, num_procs=1) as engine:
        engine.collect(CollectRequest(adversary=adversary, seed=0, n_steps=10), weights)
        req = CollectRequest(adversary=adversary, seed=1, n_steps=steps, env_ids=np.arange(n) + n)
        t = time.perf_counter()
        rollout = engine.collect(req, weights)  # plain: the total time
        total = time.perf_counter() - t
        again = CollectRequest(
            adversary=adversary, seed=1, n_steps=steps, env_ids=np.arange(n) + 2 * n
        )
        prof = cProfile.Profile()
        prof.enable()
        engine.collect(again, weights)  # profiled: the C calls' own times
        prof.disable()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    physics = sum(
        v[2] for k, v in stats.items() if k[2] == "<built-in method mujoco._functions.mj_step>"
    )
    forward = sum(
        v[2]
        for k, v in stats.items()
        if k[0] == "~" and any(f"torch.{name}" in k[2] or f" {name}" in k[2] for name in FORWARD)
    )
    return {
        "env_steps": float(rollout.n_steps),
        "total_s": total,
        "physics_s": physics,
        "forward_s": forward,
        "rest_s": total - physics - forward,
        "steps_per_s": rollout.n_steps / total,
        "bound": physics / total,
        "bound_no_overhead": physics / (physics + forward),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=500, help="env steps per env")
    p.add_argument("--envs-per-adversary", type=int, default=4)
    args = p.parse_args(argv)
    f = profile(args.env, args.steps, args.envs_per_adversary)
    load = os.getloadavg()[0]
    print(f"{args.env}, one process, {int(f['env_steps'])} env steps, load {load:.2f}")
    for part in ("physics", "forward", "rest"):
        print(f"  {part:<8} {f[part + '_s']:6.3f} s  {100 * f[part + '_s'] / f['total_s']:5.1f} %")
    print(f"  total    {f['total_s']:6.3f} s  ({f['steps_per_s']:.0f} env steps/s, not profiled)")
    print(f"  engine / physics on the same cores: <= {f['bound']:.2f} with this loop")
    print(f"    <= {f['bound_no_overhead']:.2f} with a loop of no overhead (forwards only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
