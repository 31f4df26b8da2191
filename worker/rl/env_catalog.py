"""The tasks' constants (`EnvSpec`, `ENV_SPECS`): env ids, body names, gymnasium's v5 values.

Kept apart from worker/rl/envs.py, which steps them with MuJoCo, so that
validating a config (worker/rl/config.py) needs no MuJoCo: the API process
checks train specs with it and never loads the physics (docs/service.md).
envs.py re-exports both names.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass


def _gym_asset(name: str) -> str:
    import gymnasium.envs.mujoco as gym_mujoco  # only for its asset folder

    return os.path.join(os.path.dirname(gym_mujoco.__file__), "assets", name)


@dataclass(frozen=True)
class EnvSpec:
    """A task's constants, as gymnasium's v5 envs set them."""

    env_id: str
    xml_file: str
    frame_skip: int
    ctrl_cost_weight: float
    reset_noise_scale: float
    qvel_reset_normal: bool
    """HalfCheetah draws qvel noise from a normal, the others from a uniform."""
    clip_qvel: bool
    healthy_z: tuple[float, float] | None
    """None: the task never terminates (HalfCheetah)."""
    healthy_angle: tuple[float, float]
    healthy_state: tuple[float, float] | None
    """Hopper also bounds qpos[2:], qvel."""
    body_names: tuple[str, ...]
    default_bodies: tuple[str, ...]
    feet_bodies: tuple[str, ...]
    rarl_bodies: tuple[str, ...]
    """The bodies of RARL's own experiment on this task (gym-adv's HopperHeel,
    Walker2dHeel, HalfCheetahTorso variants)."""
    forward_reward_weight: float = 1.0
    healthy_reward: float = 1.0

    @property
    def xml_path(self) -> str:
        return _gym_asset(self.xml_file)

    def resolve_bodies(self, bodies: tuple[str, ...] | str = ()) -> tuple[str, ...]:
        """() or "torso": the default; "feet": the feet variant; else the names given."""
        if bodies in ((), "", "torso", "default"):
            return self.default_bodies
        if bodies == "feet":
            return self.feet_bodies
        names = (bodies,) if isinstance(bodies, str) else tuple(bodies)
        unknown = [b for b in names if b not in self.body_names]
        if unknown:
            raise ValueError(f"unknown bodies {unknown} for {self.env_id}")
        return names


ENV_SPECS: dict[str, EnvSpec] = {
    "Hopper-v5": EnvSpec(
        env_id="Hopper-v5",
        xml_file="hopper.xml",
        frame_skip=4,
        ctrl_cost_weight=1e-3,
        reset_noise_scale=5e-3,
        qvel_reset_normal=False,
        clip_qvel=True,
        healthy_z=(0.7, float("inf")),
        healthy_angle=(-0.2, 0.2),
        healthy_state=(-100.0, 100.0),
        body_names=("torso", "thigh", "leg", "foot"),
        default_bodies=("torso",),
        feet_bodies=("foot",),
        rarl_bodies=("foot",),
    ),
    "Walker2d-v5": EnvSpec(
        env_id="Walker2d-v5",
        xml_file="walker2d_v5.xml",
        frame_skip=4,
        ctrl_cost_weight=1e-3,
        reset_noise_scale=5e-3,
        qvel_reset_normal=False,
        clip_qvel=True,
        healthy_z=(0.8, 2.0),
        healthy_angle=(-1.0, 1.0),
        healthy_state=None,
        body_names=("torso", "thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left"),
        default_bodies=("torso",),
        feet_bodies=("foot", "foot_left"),
        rarl_bodies=("foot", "foot_left"),
    ),
    "HalfCheetah-v5": EnvSpec(
        env_id="HalfCheetah-v5",
        xml_file="half_cheetah.xml",
        frame_skip=5,
        ctrl_cost_weight=0.1,
        reset_noise_scale=0.1,
        qvel_reset_normal=True,
        clip_qvel=False,
        healthy_z=None,
        healthy_angle=(-math.inf, math.inf),
        healthy_state=None,
        body_names=("torso", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"),
        default_bodies=("torso",),
        feet_bodies=("bfoot", "ffoot"),
        rarl_bodies=("torso", "bfoot", "ffoot"),
    ),
}
