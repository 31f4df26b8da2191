"""PPO throughput and learning against Stable-Baselines3's PPO, at SB3's defaults.

One run of each is 20,480 Hopper-v5 steps (10 collections of 2,048) with SB3's
PPO defaults: 64 x 64 tanh networks, n_steps 2,048 on 1 env, minibatch 64,
10 epochs, lr 3e-4, clip 0.2, gamma 0.99, lambda 0.95, max grad norm 0.5, CPU,
1 torch thread. Ours is `--method none --optimizer ppo` with those settings
(`ours_config`); SB3's is `PPO("MlpPolicy", gym.make("Hopper-v5"), ...)`.

Each run is a fresh spawned process, so each pays its own start: the figures
are `train_s` (building the trainer or the model, then training: what
steps/s divides by) and `import_s` (importing the library first). A run also
records its learning curve: the mean return of the episodes that ended in each
collection. `compare_curves` puts the two side by side with 95 % intervals.
Stable-Baselines3 is an optional dependency (the `interop` extra): without it
only our runs are made. Nothing is installed here.
"""

from __future__ import annotations

import importlib.util
import math
import multiprocessing as mp
import time
from typing import Any

import numpy as np

ENV_ID = "Hopper-v5"
STEPS = 20_480
N_STEPS = 2_048
SB3_DEFAULTS: dict[str, Any] = {
    "n_steps": N_STEPS,
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "clip_range": 0.2,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "max_grad_norm": 0.5,
}


def sb3_installed() -> bool:
    return importlib.util.find_spec("stable_baselines3") is not None


def ours_config(seed: int, steps: int = STEPS) -> Any:
    """`--method none --optimizer ppo` at SB3's PPO defaults: one env, one process."""
    from worker.rl.config import TrainConfig

    return TrainConfig(
        env_id=ENV_ID,
        method="none",
        optimizer="ppo",
        iterations=math.ceil(steps / N_STEPS),
        batch_size=N_STEPS,
        envs_per_adversary=1,
        num_procs=1,
        hidden_sizes=(64, 64),
        ppo_minibatch=SB3_DEFAULTS["batch_size"],
        ppo_epochs=SB3_DEFAULTS["n_epochs"],
        ppo_lr=SB3_DEFAULTS["learning_rate"],
        ppo_clip=SB3_DEFAULTS["clip_range"],
        gamma=SB3_DEFAULTS["gamma"],
        gae_lambda=SB3_DEFAULTS["gae_lambda"],
        seed=seed,
    )


def run_ours(seed: int, steps: int = STEPS, raw_obs: bool = False) -> dict[str, Any]:
    """One training run of ours in this process: times and the per-collection curve.

    raw_obs: the policies see raw observations, as SB3's do by default (the trainer's
    running normalizer replaced by a frozen identity; "ours-raw-obs" in the records)."""
    start = time.perf_counter()
    import torch

    from worker.rl.networks import RunningNormalizer
    from worker.rl.trainer import HerdTrainer

    class FrozenIdentity(RunningNormalizer):
        def update(self, batch: np.ndarray) -> None:
            pass

    torch.set_num_threads(1)
    config = ours_config(seed, steps)
    built = time.perf_counter()
    curve: list[float | None] = []
    parts = {"collect_s": 0.0, "update_s": 0.0}
    with HerdTrainer(config) as trainer:
        if raw_obs:
            trainer.normalizer = FrozenIdentity(trainer.task.obs_dim, clip=math.inf)
        while trainer.agent_steps < steps:
            m = trainer.run_iteration()
            curve.append(m.episode_return)
            parts["collect_s"] += m.collect_s
            parts["update_s"] += m.update_s
        n = trainer.agent_steps
    end = time.perf_counter()
    who = "ours-raw-obs" if raw_obs else "ours"
    return _record(who, seed, n, built - start, end - built, curve, **parts)


def run_sb3(seed: int, steps: int = STEPS) -> dict[str, Any]:
    """One training run of SB3's PPO in this process (SB3 must be installed)."""
    start = time.perf_counter()
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    curve: list[float | None] = []
    ended: list[float] = []

    class Curve(BaseCallback):
        def _on_step(self) -> bool:
            ended.extend(i["episode"]["r"] for i in self.locals["infos"] if "episode" in i)
            return True

        def _on_rollout_end(self) -> None:
            curve.append(float(np.mean(ended)) if ended else None)
            ended.clear()

    built = time.perf_counter()
    model = PPO("MlpPolicy", gym.make(ENV_ID), seed=seed, device="cpu", **SB3_DEFAULTS)
    model.learn(total_timesteps=steps, callback=Curve())
    end = time.perf_counter()
    return _record("sb3", seed, model.num_timesteps, built - start, end - built, curve)


def _record(
    who: str,
    seed: int,
    n: int,
    import_s: float,
    train_s: float,
    curve: list[float | None],
    **extra: float,
) -> dict[str, Any]:
    return {
        "who": who,
        "seed": seed,
        "steps": n,
        "import_s": import_s,
        "train_s": train_s,
        "steps_per_s": n / train_s,
        "curve": curve,
        **extra,
    }


def _run(job: tuple[str, int, int]) -> dict[str, Any]:
    who, seed, steps = job
    if who == "sb3":
        return run_sb3(seed, steps)
    return run_ours(seed, steps, raw_obs=who == "ours-raw-obs")


def spawn_run(who: str, seed: int, steps: int = STEPS) -> dict[str, Any]:
    """`run_ours` or `run_sb3` in a fresh spawned interpreter (its own imports and start)."""
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(_run, ((who, seed, steps),))


def interleaved(
    reps: int, steps: int = STEPS, sb3: bool | None = None, raw_obs: bool = False
) -> list[dict[str, Any]]:
    """reps rounds (ours seed i, then SB3 seed i, then with raw_obs ours on raw observations
    seed i), each run in its own process."""
    with_sb3 = sb3_installed() if sb3 is None else sb3
    who = ["ours", *(["sb3"] if with_sb3 else []), *(["ours-raw-obs"] if raw_obs else [])]
    return [spawn_run(w, seed, steps) for seed in range(reps) for w in who]


def throughput(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Median steps/s of each side, and ours over SB3's (the median of the pairs' ratios)."""
    out: dict[str, float] = {}
    ours = [r for r in runs if r["who"] == "ours"]
    sb3 = [r for r in runs if r["who"] == "sb3"]
    out["ppo_steps_per_s"] = float(np.median([r["steps_per_s"] for r in ours]))
    out["ppo_train_s"] = float(np.median([r["train_s"] for r in ours]))
    if sb3:
        out["sb3_ppo_steps_per_s"] = float(np.median([r["steps_per_s"] for r in sb3]))
        out["sb3_ppo_train_s"] = float(np.median([r["train_s"] for r in sb3]))
        ratios = [a["steps_per_s"] / b["steps_per_s"] for a, b in zip(ours, sb3, strict=False)]
        out["ppo_over_sb3"] = float(np.median(ratios))
    return out


def _difference(a: list[float], b: list[float]) -> dict[str, Any]:
    """mean(a) - mean(b) with Welch's 95 % interval and two-sided p."""
    from worker.rl.stats import welch_test

    w = welch_test(a, b)
    return {"mean": w.diff, "lower": w.lower, "upper": w.upper, "p": w.p}


def compare_curves(runs: list[dict[str, Any]], ours_name: str = "ours") -> list[dict[str, Any]]:
    """Per collection: each side's mean return over seeds with its 95 % t interval, and
    ours - SB3 with Welch's 95 % interval, p, and p Holm-adjusted over the collections
    (significant: adjusted p < 0.05). ours_name: which of our runs ("ours-raw-obs")."""
    from worker.rl.stats import holm, mean_interval

    ours = [r["curve"] for r in runs if r["who"] == ours_name]
    sb3 = [r["curve"] for r in runs if r["who"] == "sb3"]
    rows = []
    for k in range(min(len(c) for c in ours + sb3)):
        a = [c[k] for c in ours if c[k] is not None]
        b = [c[k] for c in sb3 if c[k] is not None]
        row: dict[str, Any] = {"collection": k + 1, "steps": (k + 1) * N_STEPS}
        row["ours"] = mean_interval(a).to_dict() if a else None
        row["sb3"] = mean_interval(b).to_dict() if b else None
        if len(a) >= 2 and len(b) >= 2:
            row["diff"] = _difference(a, b)
        rows.append(row)
    tested = [row for row in rows if "diff" in row]
    for row, p in zip(tested, holm([row["diff"]["p"] for row in tested]), strict=True):
        row["diff"]["p_holm"] = p
        row["significant"] = p < 0.05
    return rows


def compare_mean_return(
    runs: list[dict[str, Any]], ours_name: str = "ours"
) -> dict[str, Any] | None:
    """Each seed's mean return over all its collections (the area under its curve, per
    collection): ours - SB3 with Welch's 95 % interval, one test for the whole curve."""

    def means(who: str) -> list[float]:
        curves = [r["curve"] for r in runs if r["who"] == who]
        return [float(np.mean([x for x in c if x is not None])) for c in curves]

    ours, sb3 = means(ours_name), means("sb3")
    if min(len(ours), len(sb3)) < 2:
        return None
    return {"ours": ours, "sb3": sb3, "diff": _difference(ours, sb3)}
