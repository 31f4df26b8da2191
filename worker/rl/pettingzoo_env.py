"""The adversarial tasks as a two-player PettingZoo `ParallelEnv` (docs/interop.md).

Two agents act together each step over one `AdversarialEnv` (worker/rl/envs.py):

- "protagonist": the task's action space (gymnasium's own env's, Box float32);
- "adversary": Box [-1, 1] float64 of 2 x bodies ((x, z) per body pushed),
  clipped and scaled to +- force_bound N.

Both see the task observation (Box float64, unbounded), get rewards r and -r
(zero-sum, r the task's reward), and terminate and truncate together
(termination: the protagonist unhealthy; truncation: after `max_steps`,
1000 by default). `infos` carry the applied force. With the adversary acting
zero, the protagonist's view equals gymnasium's own env bit for bit for the
same seed and actions. Rendering is not supported (render_mode None only).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from worker.rl.gym_envs import MAX_EPISODE_STEPS, AdversarialGymEnv

PROTAGONIST = "protagonist"
ADVERSARY = "adversary"
AGENTS = (PROTAGONIST, ADVERSARY)

KWARGS = (
    "env_id",
    "adversary_bodies",
    "force_bound",
    "mass_coef",
    "mass_body",
    "friction_coef",
    "max_steps",
    "render_mode",
)
"""The kwargs `parallel_env` takes; any other is refused by name."""


class AdversarialParallelEnv(ParallelEnv[str, np.ndarray, np.ndarray]):
    """One ROLAH task with its protagonist and adversary as two PettingZoo agents.

    kwargs:
      env_id: "Hopper-v5", "Walker2d-v5" or "HalfCheetah-v5".
      adversary_bodies: the bodies pushed; None: the rarl-paper preset's;
        "torso", "feet" or body names as in TrainConfig.
      force_bound: the bound per axis in N; None: 5.0.
      mass_coef, mass_body, friction_coef: physics coefficients (worker.rl.envs.Physics).
      max_steps: the truncation horizon; 1000 as the registered gymnasium envs'.
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "rolah_adversarial_v0"}

    def __init__(
        self,
        env_id: str = "Hopper-v5",
        adversary_bodies: tuple[str, ...] | list[str] | str | None = None,
        force_bound: float | None = None,
        mass_coef: float = 1.0,
        mass_body: str | None = None,
        friction_coef: float = 1.0,
        max_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
    ) -> None:
        if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer):
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        # the gymnasium env validates the other kwargs (ValueError naming the kwarg),
        # builds the spaces and owns the seeded RNG; its adversary stays silent, the
        # adversary agent's action is applied here
        self._core = AdversarialGymEnv(
            env_id=env_id,
            adversary="none",
            adversary_bodies=adversary_bodies,
            force_bound=force_bound,
            mass_coef=mass_coef,
            mass_body=mass_body,
            friction_coef=friction_coef,
            render_mode=render_mode,
        )
        self.env_id = env_id
        self.max_steps = int(max_steps)
        self.render_mode = None
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.observation_spaces = {
            PROTAGONIST: self._core.observation_space,
            ADVERSARY: spaces.Box(
                -np.inf, np.inf, shape=self._core.observation_space.shape, dtype=np.float64
            ),
        }
        self.action_spaces = {
            PROTAGONIST: self._core.action_space,
            ADVERSARY: self._core.adversary_space,
        }
        self._steps = 0

    @property
    def bodies(self) -> tuple[str, ...]:
        return self._core.bodies

    @property
    def force_bound(self) -> float:
        return self._core.force_bound

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs, info = self._core.reset(seed=seed, options=options)
        self.agents = list(AGENTS)
        self._steps = 0
        return (
            {agent: obs.copy() for agent in AGENTS},
            {agent: dict(info) for agent in AGENTS},
        )

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        if not self.agents:
            raise RuntimeError("step after the episode ended: call reset()")
        unknown = set(actions) - set(AGENTS)
        if unknown:
            raise ValueError(f"actions for unknown agents {sorted(unknown)}; agents {AGENTS}")
        if PROTAGONIST not in actions:
            raise ValueError("actions: the protagonist's action is missing")
        env = self._core.env
        adv = actions.get(ADVERSARY)
        adv_action = (
            np.zeros(env.adversary_dim)
            if adv is None
            else np.clip(np.asarray(adv, dtype=np.float64).reshape(env.adversary_dim), -1, 1)
        )
        force = adv_action * env.force_bound
        x_before = float(env.data.qpos[0])
        obs, reward, terminated = env.step(actions[PROTAGONIST], adv_action)
        self._core._obs = obs
        self._steps += 1
        truncated = self._steps >= self.max_steps
        x_after = float(env.data.qpos[0])
        info = {
            "adversary_force": force,
            "adversary_bodies": env.bodies,
            "x_position": x_after,
            "x_velocity": (x_after - x_before) / env.task.dt,
        }
        observations = {agent: obs.copy() for agent in AGENTS}
        rewards = {PROTAGONIST: reward, ADVERSARY: -reward}
        terminations = dict.fromkeys(AGENTS, terminated)
        truncations = dict.fromkeys(AGENTS, truncated)
        infos = {agent: {**info, "adversary_force": force.copy()} for agent in AGENTS}
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        self._core.close()


def parallel_env(env_id: str = "Hopper-v5", **kwargs: Any) -> AdversarialParallelEnv:
    """The two-player env of `env_id`; kwargs as AdversarialParallelEnv's, others refused."""
    unknown = sorted(set(kwargs) - set(KWARGS))
    if unknown:
        raise ValueError(f"unknown kwarg(s) {unknown}; parallel_env takes {list(KWARGS)}")
    return AdversarialParallelEnv(env_id=env_id, **kwargs)


__all__ = ["ADVERSARY", "AGENTS", "PROTAGONIST", "AdversarialParallelEnv", "parallel_env"]
