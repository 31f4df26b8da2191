"""The adversarial tasks as registered gymnasium envs: the agent's view, the adversary inside.

`import worker.rl.gym_envs` registers (docs/interop.md):

- `rolah/HopperAdv-v5`, `rolah/Walker2dAdv-v5`, `rolah/HalfCheetahAdv-v5`,
  each with gymnasium's TimeLimit of 1000 steps;

or, without importing it first, `gymnasium.make("worker.rl.gym_envs:rolah/HopperAdv-v5")`.
Each wraps one `AdversarialEnv` (worker/rl/envs.py) whose adversary acts inside
`step`: silent (`adversary="none"`, then the env equals gymnasium's own bit
for bit), a uniform random push, or a frozen herd member of a ROLAH checkpoint
acting with its mean action. Rendering is not supported (render_mode None only).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from worker.rl.envs import ENV_SPECS, AdversarialEnv, Physics

GYM_IDS: dict[str, str] = {
    "rolah/HopperAdv-v5": "Hopper-v5",
    "rolah/Walker2dAdv-v5": "Walker2d-v5",
    "rolah/HalfCheetahAdv-v5": "HalfCheetah-v5",
}
"""Registered id -> the task (ENV_SPECS key) it wraps."""

ADVERSARIES = ("none", "random", "checkpoint")
MAX_EPISODE_STEPS = 1000
DEFAULT_FORCE_BOUND = 5.0
"""TrainConfig's default bound per axis (max_force 5.0 x adv_fraction 1.0), in N."""


class _FrozenAdversary:
    """A herd member of a checkpoint with the run's observation normalizer, or an
    evaluation's worst adversary (worker/rl/adversary_archive.py): mean actions."""

    def __init__(self, path: str, index: int, env_id: str) -> None:
        from worker.rl.adversary_archive import is_adversary_archive, load_adversary
        from worker.rl.checkpoint import load_checkpoint, load_herd
        from worker.rl.networks import RunningNormalizer

        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # not a torch file: load_checkpoint names the problem
            raw = None
        if is_adversary_archive(raw):
            self._from_adversary_archive(load_adversary(path), path, index, env_id)
            return
        archive = load_checkpoint(path)
        config = archive["config"]
        if config.env_id != env_id:
            raise ValueError(
                f"adversary_checkpoint: {path} is a run of {config.env_id}, this env is {env_id}"
            )
        herd = load_herd(path)
        if not herd:
            raise ValueError(f"adversary_checkpoint: {path} ({config.method}) has no herd")
        if not 0 <= index < len(herd):
            raise ValueError(f"adversary_index {index} out of range: the herd has {len(herd)}")
        self.policy = herd[index]
        self.normalizer = RunningNormalizer(self.policy.obs_dim)
        self.normalizer.load_state_dict(archive["normalizer"])
        self.bodies: tuple[str, ...] = tuple(config.bodies)
        self.force_bound = float(config.force_bound)

    def _from_adversary_archive(self, a: Any, path: str, index: int, env_id: str) -> None:
        if a.env_id != env_id:
            raise ValueError(
                f"adversary_checkpoint: {path} is an adversary of {a.env_id}, this env is {env_id}"
            )
        if index != 0:
            raise ValueError(f"adversary_index {index}: {path} holds one adversary (index 0)")
        self.policy, self.normalizer = a.policy, a.normalizer
        self.bodies = tuple(a.bodies)
        self.force_bound = float(a.force_bound)

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.normalizer.normalize(obs[None]))
        with torch.no_grad():
            mean = self.policy.mean(x)
        return np.clip(mean.numpy()[0].astype(np.float64), -1.0, 1.0)


class AdversarialGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """One ROLAH task as a `gymnasium.Env`, the adversary part of the env.

    kwargs (all `gymnasium.make` kwargs):
      adversary: "none" | "random" | "checkpoint"; None: "checkpoint" when
        adversary_checkpoint is given, else "none".
      adversary_checkpoint, adversary_index: the frozen herd member (checkpoint mode).
      adversary_bodies: the bodies pushed; None: the rarl-paper preset's (or the
        checkpoint's); "torso", "feet" or body names as in TrainConfig.
      force_bound: the bound per axis in N; None: 5.0 (or the checkpoint's).
      mass_coef, mass_body, friction_coef: physics coefficients (worker.rl.envs.Physics).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env_id: str = "Hopper-v5",
        adversary: str | None = None,
        adversary_checkpoint: str | os.PathLike[str] | None = None,
        adversary_index: int = 0,
        adversary_bodies: tuple[str, ...] | list[str] | str | None = None,
        force_bound: float | None = None,
        mass_coef: float = 1.0,
        mass_body: str | None = None,
        friction_coef: float = 1.0,
        render_mode: str | None = None,
    ) -> None:
        if env_id not in ENV_SPECS:
            raise ValueError(f"env_id {env_id!r} unknown; one of {sorted(ENV_SPECS)}")
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r}: rendering is not supported")
        if adversary is None:
            adversary = "checkpoint" if adversary_checkpoint is not None else "none"
        if adversary not in ADVERSARIES:
            raise ValueError(f"adversary {adversary!r} unknown; one of {list(ADVERSARIES)}")
        if (adversary == "checkpoint") != (adversary_checkpoint is not None):
            raise ValueError(
                "adversary_checkpoint is needed with adversary 'checkpoint' and only with it"
            )
        if force_bound is not None and not (np.isfinite(force_bound) and force_bound >= 0):
            raise ValueError(f"force_bound must be finite and >= 0, got {force_bound!r}")
        for name, coef in (("mass_coef", mass_coef), ("friction_coef", friction_coef)):
            if not (np.isfinite(coef) and coef > 0):
                raise ValueError(f"{name} must be finite and > 0, got {coef!r}")
        spec = ENV_SPECS[env_id]
        if mass_body is not None and mass_body not in spec.body_names:
            raise ValueError(f"mass_body {mass_body!r} unknown; one of {list(spec.body_names)}")

        self.adversary = adversary
        self._frozen: _FrozenAdversary | None = None
        if adversary_checkpoint is not None:
            self._frozen = _FrozenAdversary(
                os.fspath(adversary_checkpoint), adversary_index, env_id
            )
        default_bodies = self._frozen.bodies if self._frozen else spec.rarl_bodies
        try:
            bodies = (
                default_bodies
                if adversary_bodies is None
                else spec.resolve_bodies(
                    adversary_bodies
                    if isinstance(adversary_bodies, str)
                    else tuple(adversary_bodies)
                )
            )
        except ValueError as exc:
            raise ValueError(f"adversary_bodies: {exc}") from None
        if self._frozen and bodies != self._frozen.bodies:
            raise ValueError(
                f"adversary_bodies {list(bodies)}: the checkpoint's adversary pushes "
                f"{list(self._frozen.bodies)}"
            )
        if force_bound is None:
            force_bound = self._frozen.force_bound if self._frozen else DEFAULT_FORCE_BOUND
        physics = Physics(mass_coef=mass_coef, mass_body=mass_body, friction_coef=friction_coef)
        self.env = AdversarialEnv(env_id, bodies, float(force_bound), 1.0, physics)
        self.render_mode = None

        nq, nv = self.env.model.nq, self.env.model.nv
        obs_dim = nq - 1 + nv
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        ctrl = self.env.model.actuator_ctrlrange.copy().astype(np.float32)
        self.action_space = spaces.Box(low=ctrl[:, 0], high=ctrl[:, 1], dtype=np.float32)
        self.adversary_space = spaces.Box(
            -1.0, 1.0, shape=(self.env.adversary_dim,), dtype=np.float64
        )
        """The adversary's action space ([-1, 1] per axis, x then z per body)."""
        self._obs = np.zeros(obs_dim)

    @property
    def bodies(self) -> tuple[str, ...]:
        return self.env.bodies

    @property
    def force_bound(self) -> float:
        return self.env.force_bound

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # one RNG, gymnasium's: the reset noise draws from it as gymnasium's env does,
        # then the random adversary's pushes
        self.env.rng = self.np_random
        self._obs = self.env.reset()
        return self._obs, {"x_position": float(self.env.data.qpos[0])}

    def _adversary_action(self) -> np.ndarray | None:
        if self.adversary == "random":
            return self.np_random.uniform(-1.0, 1.0, size=self.env.adversary_dim)
        if self._frozen is not None:
            return self._frozen.act(self._obs)
        return None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        adv = self._adversary_action()
        force = (
            np.zeros(self.env.adversary_dim)
            if adv is None
            else np.clip(adv, -1.0, 1.0) * self.env.force_bound
        )
        x_before = float(self.env.data.qpos[0])
        obs, reward, terminated = self.env.step(action, adv)
        self._obs = obs
        x_after = float(self.env.data.qpos[0])
        info = {
            "adversary_force": force,
            "adversary_bodies": self.env.bodies,
            "x_position": x_after,
            "x_velocity": (x_after - x_before) / self.env.task.dt,
        }
        return obs, reward, terminated, False, info


def register() -> None:
    """Register the ids with gymnasium (idempotent; done on import of this module)."""
    for gym_id, env_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(
                id=gym_id,
                entry_point="worker.rl.gym_envs:AdversarialGymEnv",
                max_episode_steps=MAX_EPISODE_STEPS,
                kwargs={"env_id": env_id},
            )


register()
