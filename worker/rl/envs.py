"""Adversarial MuJoCo tasks: gymnasium's Hopper, Walker2d and HalfCheetah (v5) plus a pusher.

The physics, observations, rewards, terminations and reset noise are
gymnasium's own, computed here on batches of environments (`Task`), so the
rollout engine can step raw `MjData` with `mj_step(nstep=frame_skip)` and no
per-env Python objects. `AdversarialEnv` is the one-env form for tests,
rendering and notebooks; with the adversary silent it equals gymnasium's env
bit for bit for the same seed and actions (tests/unit/test_envs.py).

The adversary follows RARL (gym-adv): a 2-D force (x and z) on each named
body through `data.xfrc_applied`, set before every env step and cleared
after it; its action lies in [-1, 1] per axis and is scaled to +- bound,
bound = max_force * adv_fraction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

# The catalog lives in env_catalog.py (no MuJoCo there); `from worker.rl.envs import
# ENV_SPECS, EnvSpec` keeps working for the RL core.
from worker.rl.env_catalog import ENV_SPECS, EnvSpec


@dataclass(frozen=True)
class Physics:
    """Model parameters of one env instance (the evaluation suite varies them)."""

    mass_coef: float = 1.0
    """Scales body masses (and inertias, keeping each body's shape)."""
    mass_body: str | None = None
    """None: every body; else only this one."""
    friction_coef: float = 1.0
    """Scales every geom's friction (MuJoCo takes the larger of two contacting geoms')."""


NOMINAL = Physics()


@cache
def _base_model(env_id: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(ENV_SPECS[env_id].xml_path)


def build_model(env_id: str, physics: Physics = NOMINAL) -> mujoco.MjModel:
    """A fresh MjModel of the task with `physics` applied."""
    model = mujoco.MjModel.from_xml_path(ENV_SPECS[env_id].xml_path)
    if physics.mass_body is None:
        bodies = np.arange(1, model.nbody)
    else:
        bodies = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, physics.mass_body)])
        if bodies[0] < 0:
            raise ValueError(f"unknown body {physics.mass_body!r} for {env_id}")
    model.body_mass[bodies] *= physics.mass_coef
    model.body_inertia[bodies] *= physics.mass_coef
    model.geom_friction[:] *= physics.friction_coef
    return model


class Task:
    """Batched observations, rewards and terminations of one EnvSpec."""

    def __init__(self, spec: EnvSpec, model: mujoco.MjModel | None = None) -> None:
        model = model if model is not None else _base_model(spec.env_id)
        self.spec = spec
        self.nq, self.nv, self.nu = model.nq, model.nv, model.nu
        self.obs_dim = self.nq - 1 + self.nv
        self.dt = model.opt.timestep * spec.frame_skip
        self.init_qpos = model.qpos0.copy()
        self.init_qvel = np.zeros(self.nv)

    def observe(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """(E, obs_dim) float64 from (E, nq), (E, nv): qpos without x, then qvel."""
        velocity = np.clip(qvel, -10, 10) if self.spec.clip_qvel else qvel
        return np.concatenate((qpos[:, 1:], velocity), axis=1)

    def is_healthy(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        spec = self.spec
        if spec.healthy_z is None:
            return np.ones(qpos.shape[0], dtype=bool)
        z, angle = qpos[:, 1], qpos[:, 2]
        healthy = (spec.healthy_z[0] < z) & (z < spec.healthy_z[1])
        healthy &= (spec.healthy_angle[0] < angle) & (angle < spec.healthy_angle[1])
        if spec.healthy_state is not None:
            state = np.concatenate((qpos, qvel), axis=1)[:, 2:]
            low, high = spec.healthy_state
            healthy &= np.all((low < state) & (state < high), axis=1)
        return healthy

    def reward(
        self, x_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(reward, terminated) of one step, in gymnasium's operation order."""
        spec = self.spec
        x_velocity = (qpos[:, 0] - x_before) / self.dt
        forward = spec.forward_reward_weight * x_velocity
        ctrl_cost = spec.ctrl_cost_weight * np.sum(np.square(action), axis=1)
        if spec.healthy_z is None:
            return forward - ctrl_cost, np.zeros(qpos.shape[0], dtype=bool)
        healthy = self.is_healthy(qpos, qvel)
        return (forward + healthy * spec.healthy_reward) - ctrl_cost, ~healthy

    def reset_state(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Initial (qpos, qvel), drawing from rng as gymnasium's reset_model does."""
        scale = self.spec.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(low=-scale, high=scale, size=self.nq)
        if self.spec.qvel_reset_normal:
            qvel = self.init_qvel + scale * rng.standard_normal(self.nv)
        else:
            qvel = self.init_qvel + rng.uniform(low=-scale, high=scale, size=self.nv)
        return qpos, qvel


def reset_data(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray, qvel: np.ndarray):
    """gymnasium's reset: mj_resetData, set the state, mj_forward."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_forward(model, data)


def body_ids(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in names]
    if min(ids) < 0:
        raise ValueError(f"unknown bodies {names}")
    return np.array(ids, dtype=np.int64)


class AdversarialEnv:
    """One adversarial env: `step(action, adversary_action)`, gymnasium-like."""

    def __init__(
        self,
        env_id: str = "Hopper-v5",
        bodies: tuple[str, ...] | str = (),
        max_force: float = 5.0,
        adv_fraction: float = 0.25,
        physics: Physics = NOMINAL,
    ) -> None:
        self.spec = ENV_SPECS[env_id]
        self.model = build_model(env_id, physics)
        self.data = mujoco.MjData(self.model)
        self.task = Task(self.spec, self.model)
        self.bodies = self.spec.resolve_bodies(bodies)
        self.body_ids = body_ids(self.model, self.bodies)
        self.force_bound = max_force * adv_fraction
        self.adversary_dim = 2 * len(self.bodies)
        self.rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # gymnasium's seeding: Generator(PCG64(SeedSequence(seed)))
            self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
        qpos, qvel = self.task.reset_state(self.rng)
        reset_data(self.model, self.data, qpos, qvel)
        return self._obs()

    def _obs(self) -> np.ndarray:
        return self.task.observe(self.data.qpos[None], self.data.qvel[None])[0]

    def step(
        self, action: np.ndarray, adversary_action: np.ndarray | None = None
    ) -> tuple[np.ndarray, float, bool]:
        """(obs, reward, terminated) after one env step (frame_skip physics steps)."""
        apply_force(self.data, self.body_ids, adversary_action, self.force_bound)
        x_before = np.array([self.data.qpos[0]])
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=self.spec.frame_skip)
        self.data.xfrc_applied[:] = 0.0
        qpos, qvel = self.data.qpos[None], self.data.qvel[None]
        reward, terminated = self.task.reward(x_before, qpos, qvel, np.asarray(action)[None])
        return self._obs(), float(reward[0]), bool(terminated[0])


def apply_force(
    data: mujoco.MjData, ids: np.ndarray, adversary_action: np.ndarray | None, bound: float
) -> None:
    """Write the adversary's (x, z) force per body into xfrc_applied; None: no force."""
    if adversary_action is None:
        return
    force = np.clip(np.asarray(adversary_action, dtype=np.float64), -1.0, 1.0) * bound
    data.xfrc_applied[ids, 0] = force[0::2]
    data.xfrc_applied[ids, 2] = force[1::2]
