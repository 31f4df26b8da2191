"""Train SB3 PPO on rolah/HopperAdv-v5 against a frozen ROLAH adversary; save its zip.

    .venv/bin/python benchmarks/interop_sb3.py --adversary CK.pt --steps 20000 --out ppo.zip

The adversary is member `--member` of the checkpoint's herd (adversary="checkpoint",
worker/rl/gym_envs.py), pushing with that run's bodies and bound. docs/interop.md runs it
in its worked example, then evaluates the zip beside the ROLAH agent with `rolah evaluate`.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch

import worker.rl.gym_envs  # noqa: F401  (registers the rolah/ ids)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--adversary", required=True, help="a ROLAH checkpoint with a herd")
    p.add_argument("--member", type=int, default=0, help="which herd member pushes")
    p.add_argument("--steps", type=int, default=20_000, help="PPO's env steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the SB3 zip to write")
    args = p.parse_args(argv)
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = gym.make(
        "rolah/HopperAdv-v5",
        adversary="checkpoint",
        adversary_checkpoint=args.adversary,
        adversary_index=args.member,
    )
    model = PPO("MlpPolicy", env, seed=args.seed, device="cpu", n_steps=1024, batch_size=64)
    model.learn(args.steps)
    model.save(args.out)
    print(f"PPO, {args.steps} steps against {args.adversary} member {args.member}: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
