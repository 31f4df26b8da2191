"""`rolah bench`: throughput of the rollout engine and the optimizer, all measured in one run.

Figures (env steps/s; one env step = frame_skip physics steps):
- physics_steps_per_s: MuJoCo alone, `mujoco.rollout` on the same number of
  threads as the engine's processes, replaying the engine's own controls and
  adversary forces (CTRL | XFRC_APPLIED) from the same initial states.
- engine_steps_per_s: the engine collecting with the agent and a 10-adversary
  herd (3 x 256 policies evaluated every step), 4 envs per adversary.
- gym_loop_steps_per_s: gymnasium SyncVectorEnv (8 envs) with one batched
  torch forward of the agent per step and each env's adversary (of a
  10-member herd) evaluated on its own: how a gym-style RARL/RAP loop collects.
- rolah_iteration_s: one full ROLAH iteration at paper settings.
- service_iteration_s: the same iteration through a real `rolah serve --workers 1` worker
  (benchmarks/bench_service.py, a subprocess), and service_over_rolah; `--no-service`
  leaves them out.
- trpo_update_s: one TRPO update on 4,000 samples (3 x 256).
- ppo_steps_per_s: `--method none --optimizer ppo` at Stable-Baselines3's PPO
  defaults (Hopper-v5, 20,480 steps, 1 env, 64 x 64, minibatch 64, 10 epochs),
  a fresh process per run, 1 torch thread; sb3_ppo_steps_per_s: SB3's PPO on
  the same settings, alternating with ours, when SB3 is installed, and
  ppo_over_sb3 (`worker/rl/bench_ppo.py`; benchmarks/bench_ppo_sb3.py adds the
  learning curves).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import torch

from worker.rl.config import TrainConfig
from worker.rl.cores import usable_cores
from worker.rl.envs import ENV_SPECS, build_model, reset_data
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
from worker.rl.rollout import CollectRequest, HerdWeights, Rollout, RolloutEngine


def _policies(env_id: str, m: int) -> tuple[GaussianMLPPolicy, list[GaussianMLPPolicy]]:
    model = build_model(env_id)
    obs_dim = model.nq - 1 + model.nv
    torch.manual_seed(0)
    agent = GaussianMLPPolicy(obs_dim, model.nu)
    herd = [GaussianMLPPolicy(obs_dim, 2) for _ in range(m)]
    return agent, herd


def bench_engine(env_id: str, procs: int, steps: int) -> tuple[float, Rollout, CollectRequest]:
    agent, herd = _policies(env_id, 10)
    weights = HerdWeights.pack(RunningNormalizer(agent.obs_dim), agent, herd)
    adversary = np.repeat(np.arange(10), 4)
    with RolloutEngine(env_id, num_procs=procs) as engine:
        engine.collect(CollectRequest(adversary=adversary, seed=0, n_steps=10), weights)  # warm up
        req = CollectRequest(adversary=adversary, seed=1, n_steps=steps, env_ids=np.arange(40) + 40)
        t = time.perf_counter()
        rollout = engine.collect(req, weights)
        elapsed = time.perf_counter() - t
    return rollout.n_steps / elapsed, rollout, req


def bench_physics(env_id: str, threads: int, rollout: Rollout, req: CollectRequest) -> float:
    """mujoco.rollout replaying the engine's controls and forces, no Python in the loop."""
    spec = ENV_SPECS[env_id]
    model = build_model(env_id)
    data = mujoco.MjData(model)
    assert rollout.rewards is not None and rollout.agent_actions is not None
    assert rollout.adversary_actions is not None
    T, E = rollout.rewards.shape
    state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    states = np.zeros((E, mujoco.mj_stateSize(model, state_spec)))
    rng = np.random.default_rng(0)
    from worker.rl.envs import Task

    task = Task(spec, model)
    for i in range(E):
        reset_data(model, data, *task.reset_state(rng))
        mujoco.mj_getState(model, data, states[i], state_spec)
    ctrl = np.clip(rollout.agent_actions, -1, 1).transpose(1, 0, 2)
    xfrc = np.zeros((E, T, model.nbody * 6))
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    force = np.clip(rollout.adversary_actions, -1, 1).transpose(1, 0, 2) * 1.25
    xfrc[:, :, torso * 6 + 0] = force[..., 0]
    xfrc[:, :, torso * 6 + 2] = force[..., 1]
    control = np.repeat(np.concatenate([ctrl, xfrc], axis=2), spec.frame_skip, axis=1)
    control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
    with mujoco.rollout.Rollout(nthread=threads) as runner:
        datas = [mujoco.MjData(model) for _ in range(threads)]
        t = time.perf_counter()
        runner.rollout(model, datas, states, control, control_spec=control_spec)
        elapsed = time.perf_counter() - t
    return E * T / elapsed


def bench_gym_loop(env_id: str, steps: int, n_envs: int = 8) -> float:
    """SyncVectorEnv of gymnasium envs, each pushed by its own adversary of a 10-member herd.

    Per vector step: one batched agent forward for all envs, then each env's
    adversary evaluated on its own observation (how a gym-style RARL/RAP
    loop runs its adversaries), the force written through a wrapper.
    """
    import gymnasium as gym

    class Pushed(gym.Wrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            data = env.unwrapped.data  # type: ignore[attr-defined]
            model = env.unwrapped.model  # type: ignore[attr-defined]
            self.xfrc = data.xfrc_applied
            self.torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
            self.force = np.zeros(2)

        def step(self, action):  # type: ignore[no-untyped-def]
            self.xfrc[self.torso, [0, 2]] = self.force
            out = self.env.step(action)
            self.xfrc[self.torso] = 0.0
            return out

    torch.set_num_threads(1)  # as each engine process does: small forwards, no thread overhead
    envs = gym.vector.SyncVectorEnv([lambda: Pushed(gym.make(env_id)) for _ in range(n_envs)])
    agent, herd = _policies(env_id, 10)
    pushers = [e for e in envs.envs]
    obs, _ = envs.reset(seed=0)
    t = time.perf_counter()
    for _ in range(steps):
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            mean = agent.mean(x)
            action = mean + torch.exp(agent.log_std) * torch.randn_like(mean)
            for i, env in enumerate(pushers):
                push = herd[i % len(herd)].mean(x[i : i + 1])[0].numpy()
                env.force = np.clip(push, -1.0, 1.0) * 1.25  # type: ignore[attr-defined]
        obs, *_ = envs.step(np.clip(action.numpy(), -1, 1))
    elapsed = time.perf_counter() - t
    envs.close()
    torch.set_num_threads(usable_cores())
    return steps * n_envs / elapsed


def bench_iteration(env_id: str, procs: int, iterations: int) -> dict[str, float]:
    from worker.rl.trainer import HerdTrainer

    config = TrainConfig(env_id=env_id, method="rolah", num_procs=procs)  # paper settings
    with HerdTrainer(config) as trainer:
        trainer.run_iteration()  # warm up (process start, first allocations)
        runs = [trainer.run_iteration() for _ in range(iterations)]
    return {
        "rolah_iteration_s": float(np.mean([m.wall_time_s for m in runs])),
        "rolah_collect_s": float(np.mean([m.collect_s for m in runs])),
        "rolah_update_s": float(np.mean([m.update_s for m in runs])),
        "rolah_iteration_env_steps": float(runs[-1].env_steps - runs[-2].env_steps)
        if len(runs) > 1
        else float(runs[-1].env_steps) / (iterations + 1),
    }


def bench_trpo(env_id: str, rollout: Rollout, repeats: int) -> float:
    from worker.rl.batches import policy_batch
    from worker.rl.networks import ValueMLP
    from worker.rl.optim import TRPO, TRPOConfig

    agent, _ = _policies(env_id, 0)
    value = ValueMLP(agent.obs_dim)
    part = rollout.select(np.arange(40))
    batch = policy_batch(part, part.agent_actions, value, 1.0, 0.995, 0.97)  # type: ignore[arg-type]
    n = 4000
    batch = type(batch)(*(t[:n] for t in batch))
    trpo = TRPO(agent, value, TRPOConfig(), seed=0)
    trpo.update(batch)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        trpo.update(batch)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_ppo_figures(reps: int) -> dict[str, float]:
    """PPO at SB3's defaults on Hopper-v5 against SB3's PPO (when installed), alternating."""
    if reps < 1:
        return {}
    from worker.rl import bench_ppo

    return bench_ppo.throughput(bench_ppo.interleaved(reps))


SERVICE_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_service.py"


def bench_service_figures(iterations: int) -> dict[str, float]:
    """service_iteration_s: the same paper-settings iteration through a real `rolah serve
    --workers 1` (benchmarks/bench_service.py, run as a subprocess: the RL core imports
    nothing of the service); {} where that script is not at hand (an installed package)."""
    if not SERVICE_BENCH.is_file():
        print(f"rolah bench: no {SERVICE_BENCH}: service_iteration_s left out", file=sys.stderr)
        return {}
    cmd = [sys.executable, str(SERVICE_BENCH), "--service-only", "--json"]
    out = subprocess.run(
        [*cmd, "--iterations", str(iterations)], capture_output=True, text=True, check=True
    )
    figures: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return figures


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rolah bench", description=__doc__)
    p.add_argument("--env", default="Hopper-v5", choices=sorted(ENV_SPECS))
    p.add_argument("--procs", type=int, default=0, help="engine processes (0: one per core)")
    p.add_argument("--steps", type=int, default=500, help="steps per env for the engine")
    p.add_argument("--iterations", type=int, default=2, help="timed ROLAH iterations")
    p.add_argument(
        "--ppo-reps", type=int, default=1, help="PPO runs (ours, and SB3's if installed); 0: none"
    )
    p.add_argument(
        "--no-service",
        action="store_true",
        help="leave out service_iteration_s (the iteration through a real rolah serve worker)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.steps < 10:
        p.error("--steps: at least 10")
    if args.iterations < 1:
        p.error("--iterations: at least 1")
    procs = args.procs or usable_cores()
    engine, rollout, req = bench_engine(args.env, procs, args.steps)
    physics = bench_physics(args.env, procs, rollout, req)
    gym_loop = bench_gym_loop(args.env, max(100, args.steps))
    trpo = bench_trpo(args.env, rollout, repeats=3)
    iteration = bench_iteration(args.env, procs, args.iterations)
    ppo = bench_ppo_figures(args.ppo_reps)
    service = {} if args.no_service else bench_service_figures(args.iterations)
    if "service_iteration_s" in service:
        service["service_over_rolah"] = (
            service["service_iteration_s"] / iteration["rolah_iteration_s"]
        )
    result = {
        "env": args.env,
        "procs": procs,
        "cores": os.cpu_count(),
        "physics_steps_per_s": physics,
        "engine_steps_per_s": engine,
        "gym_loop_steps_per_s": gym_loop,
        "engine_over_physics": engine / physics,
        "engine_over_gym_loop": engine / gym_loop,
        "trpo_update_s": trpo,
        **iteration,
        **service,
        **ppo,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>28}: {v:.3f}" if isinstance(v, float) else f"{k:>28}: {v}")
    return 0
