"""Learning benchmark: our TRPO and PPO (method none) against Stable-Baselines3's PPO on Hopper-v5.

Same env-step budget (default 200k), same seeds, run side by side:
    .venv/bin/pip install stable-baselines3
    .venv/bin/python benchmarks/learning_curves.py --steps 200000 --seeds 0 1 2 --out docs/learning

Each run reports the returns of its training episodes along the way (the
curve) and, at the end, 10 evaluation episodes with the deterministic (mean)
action on gymnasium's own env (the final figure). SB3 runs with its
documented PPO defaults (MlpPolicy 64 x 64, n_steps 2048, 10 epochs, batch
64); ours with the paper's settings (3 x 256, batch 4000, gamma 0.995,
lambda 0.97).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np


def evaluate(act, env_id: str, seed: int, episodes: int = 10) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + 100 * seed + ep)
        done, total = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total += float(r)
            done = term or trunc
        returns.append(total)
    return float(np.mean(returns))


def run_ours(optimizer: str, env_id: str, steps: int, seed: int) -> dict:
    import torch

    from worker.rl.checkpoint import Agent
    from worker.rl.config import TrainConfig
    from worker.rl.trainer import HerdTrainer

    torch.set_num_threads(1)
    config = TrainConfig(env_id=env_id, method="none", optimizer=optimizer, seed=seed, num_procs=1)
    curve = []
    start = time.perf_counter()
    with HerdTrainer(config) as trainer:
        while trainer.agent_steps < steps:
            m = trainer.run_iteration()
            if m.episode_return is not None:
                curve.append((m.agent_steps, m.episode_return))
        agent = Agent(trainer.agent, trainer.normalizer, config, trainer.iteration)
        final = evaluate(agent.act, env_id, seed)
    return {"curve": curve, "final": final, "wall_s": time.perf_counter() - start}


def run_sb3(env_id: str, steps: int, seed: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    curve: list[tuple[int, float]] = []

    class Curve(BaseCallback):
        def _on_rollout_end(self) -> None:
            if self.model.ep_info_buffer:
                recent = [e["r"] for e in list(self.model.ep_info_buffer)[-10:]]
                curve.append((self.num_timesteps, float(np.mean(recent))))

        def _on_step(self) -> bool:
            return True

    start = time.perf_counter()
    model = PPO("MlpPolicy", gym.make(env_id), seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps, callback=Curve())
    final = evaluate(lambda o: model.predict(o, deterministic=True)[0], env_id, seed)
    return {"curve": curve, "final": final, "wall_s": time.perf_counter() - start}


def run_job(job: tuple[str, str, int, int]) -> tuple[str, int, dict]:
    algo, env_id, steps, seed = job
    result = (
        run_sb3(env_id, steps, seed) if algo == "sb3-ppo" else run_ours(algo, env_id, steps, seed)
    )
    print(
        f"{algo} seed {seed}: final {result['final']:.1f} in {result['wall_s']:.0f} s", flush=True
    )
    return algo, seed, result


def plot(results: dict, path: Path, env_id: str, steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    grid = np.linspace(0, steps, 41)
    for algo, runs in results.items():
        ys = [np.interp(grid, *np.array(r["curve"]).T) for r in runs.values() if r["curve"]]
        mean, std = np.mean(ys, axis=0), np.std(ys, axis=0)
        ax.plot(grid, mean, label=algo)
        ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel("training episode return")
    ax.set_title(f"{env_id}: mean +- std over seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--algos", nargs="+", default=["trpo", "ppo", "sb3-ppo"])
    p.add_argument("--procs", type=int, default=2)
    p.add_argument("--out", default="docs/learning")
    p.add_argument("--merge", action="store_true", help="keep OUT/results.json's other algos")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(a, args.env, args.steps, s) for a in args.algos for s in args.seeds]
    with mp.get_context("spawn").Pool(args.procs) as pool:
        done = pool.map(run_job, jobs, chunksize=1)
    results: dict[str, dict[int, dict]] = {}
    if args.merge and (out / "results.json").exists():
        old = json.loads((out / "results.json").read_text())["runs"]
        results = {a: {int(s): r for s, r in runs.items()} for a, runs in old.items()}
    for algo, seed, _ in done:
        results.setdefault(algo, {}).pop(seed, None)
    for algo, seed, result in done:
        results.setdefault(algo, {})[seed] = result
    summary = {
        algo: {
            "final_mean": float(np.mean([r["final"] for r in runs.values()])),
            "final_std": float(np.std([r["final"] for r in runs.values()])),
            "finals": [runs[s]["final"] for s in sorted(runs)],
            "wall_s": [runs[s]["wall_s"] for s in sorted(runs)],
        }
        for algo, runs in results.items()
    }
    (out / "results.json").write_text(
        json.dumps({"env": args.env, "steps": args.steps, "summary": summary, "runs": results})
    )
    plot(results, out / "curves.png", args.env, args.steps)
    for algo, s in summary.items():
        print(f"{algo:>8}: {s['final_mean']:.1f} +- {s['final_std']:.1f}  {s['finals']}")


if __name__ == "__main__":
    main()
