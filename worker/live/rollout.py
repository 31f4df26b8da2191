"""The rollout the live view shows: the agent under its current worst adversary.

`Snapshot.of(trainer, returns)` copies the agent, its normalizer and the
adversary with the lowest estimated return (the strongest) on the training
thread; `play` runs one episode of it in the background, recording every
geom's pose and the adversary's force per env step.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import torch

from worker.rl.checkpoint import Agent
from worker.rl.envs import AdversarialEnv
from worker.rl.networks import GaussianMLPPolicy


@dataclass
class Snapshot:
    """Frozen copies of what a rollout needs; safe to use off the training thread."""

    agent: Agent
    adversary: GaussianMLPPolicy | None
    adversary_index: int | None
    env_id: str
    bodies: tuple[str, ...]
    max_force: float
    adv_fraction: float
    iteration: int

    @classmethod
    def of(cls, trainer: Any, returns: list[float]) -> Snapshot:
        """Copy the trainer's agent and its worst adversary (argmin of `returns`)."""
        c = trainer.config
        worst = int(np.argmin(returns)) if returns else None
        policy = copy.deepcopy(trainer.agent)
        agent = Agent(policy, copy.deepcopy(trainer.normalizer), c, int(trainer.iteration))
        adversary = None if worst is None else copy.deepcopy(trainer.herd[worst])
        return cls(
            agent,
            adversary,
            worst,
            c.env_id,
            tuple(trainer.bodies),
            c.max_force,
            c.adv_fraction,
            int(trainer.iteration),
        )


@dataclass
class Recording:
    """A replay recording: per env step t, geom poses, the pushed bodies' positions and forces,
    the reward."""

    iteration: int
    adversary_index: int | None
    dt: float
    geom_pos: list[np.ndarray] = field(default_factory=list)
    """(ngeom, 3) per step."""
    geom_quat: list[np.ndarray] = field(default_factory=list)
    """(ngeom, 4) wxyz per step."""
    body_pos: list[np.ndarray] = field(default_factory=list)
    """(nbodies, 3) per step: where the forces act."""
    force: list[np.ndarray] = field(default_factory=list)
    """(nbodies, 3) per step, in newtons."""
    total_return: float = 0.0

    def __len__(self) -> int:
        return len(self.geom_pos)


def geom_quats(data: mujoco.MjData) -> np.ndarray:
    """(ngeom, 4) wxyz quaternions of data.geom_xmat."""
    out = np.empty((data.geom_xmat.shape[0], 4))
    for i, mat in enumerate(data.geom_xmat):
        mujoco.mju_mat2Quat(out[i], mat)
    return out


def adversary_action(snapshot: Snapshot, obs: np.ndarray) -> np.ndarray | None:
    if snapshot.adversary is None:
        return None
    x = torch.from_numpy(snapshot.agent.normalizer.normalize(obs[None]))
    with torch.no_grad():
        return np.clip(snapshot.adversary.mean(x).numpy()[0], -1.0, 1.0)


def record_step(rollout: Recording, env: AdversarialEnv, force: np.ndarray) -> None:
    rollout.geom_pos.append(env.data.geom_xpos.copy())
    rollout.geom_quat.append(geom_quats(env.data))
    rollout.body_pos.append(env.data.xpos[env.body_ids].copy())
    rollout.force.append(force)


def make_env(snapshot: Snapshot) -> AdversarialEnv:
    return AdversarialEnv(
        snapshot.env_id, snapshot.bodies, snapshot.max_force, snapshot.adv_fraction
    )


def play(snapshot: Snapshot, steps: int, seed: int = 0, on_step: Any = None) -> Recording:
    """One deterministic episode (at most `steps` env steps); `on_step(env)` after each."""
    env = make_env(snapshot)
    obs = env.reset(seed=seed)
    rollout = Recording(snapshot.iteration, snapshot.adversary_index, env.task.dt)
    nb = len(env.body_ids)
    record_step(rollout, env, np.zeros((nb, 3)))
    for _ in range(steps):
        push = adversary_action(snapshot, obs)
        force = np.zeros((nb, 3))
        if push is not None:
            scaled = np.clip(push, -1.0, 1.0) * env.force_bound
            force[:, 0], force[:, 2] = scaled[0::2], scaled[1::2]
        obs, reward, terminated = env.step(snapshot.agent.act(obs), push)
        rollout.total_return += reward
        record_step(rollout, env, force)
        if on_step is not None:
            on_step(env)
        if terminated:
            break
    return rollout
