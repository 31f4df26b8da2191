"""Checkpoints: a versioned archive written atomically and loaded with weights_only=True only.

The archive is one `torch.save` of plain containers and tensors: the config
(as JSON text), the agent, every adversary, their value networks and
optimizer states, the observation normalizer, RNG states, the rollout
engine's env states and the iteration counter. Nothing in it needs pickle
beyond what `torch.load(weights_only=True)` accepts.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from worker.rl.config import TrainConfig
from worker.rl.envs import ENV_SPECS, Task
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer

FORMAT = "rolah-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """The file is not a checkpoint this version of ROLAH can load."""


def system_info() -> dict[str, str]:
    import mujoco

    return {
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "mujoco": str(mujoco.__version__),
        "numpy": str(np.__version__),
        "platform": platform.platform(),
    }


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """Write atomically (`atomic_save`) with the format, version and system stamped."""
    atomic_save(path, {"format": FORMAT, "version": VERSION, "system": system_info(), **payload})


def atomic_save(path: str | os.PathLike[str], archive: dict[str, Any]) -> None:
    """torch.save to a temp file in the same folder, fsync, os.replace, fsync the folder."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(archive, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load with `torch.load(weights_only=True)`; never falls back to full pickle."""
    try:
        archive = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign or torn files
        raise CheckpointError(f"{path}: not a loadable checkpoint ({type(exc).__name__})") from exc
    if not isinstance(archive, dict) or archive.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a ROLAH checkpoint")
    if archive.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {archive.get('version')} != {VERSION}")
    archive["config"] = TrainConfig.from_dict(json.loads(archive["config"]))
    return archive


@dataclass
class Agent:
    """A trained agent, ready to act: policy + the normalizer it was trained with."""

    policy: GaussianMLPPolicy
    normalizer: RunningNormalizer
    config: TrainConfig
    iteration: int

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions in [-1, 1] for a batch (or one) of raw observations."""
        x = torch.from_numpy(self.normalizer.normalize(np.atleast_2d(obs)))
        with torch.no_grad():
            mean = self.policy.mean(x)
            if not deterministic:
                mean = mean + torch.exp(self.policy.log_std) * torch.randn_like(mean)
        out = np.clip(mean.numpy(), -1.0, 1.0)
        return out[0] if np.ndim(obs) == 1 else out


def build_policy(config: TrainConfig, adversary: bool = False) -> GaussianMLPPolicy:
    spec = ENV_SPECS[config.env_id]
    task = Task(spec)
    act_dim = 2 * len(config.bodies) if adversary else task.nu
    return GaussianMLPPolicy(task.obs_dim, act_dim, config.hidden_sizes)


def load_agent(path: str | os.PathLike[str]) -> Agent:
    archive = load_checkpoint(path)
    config = archive["config"]
    policy = build_policy(config)
    policy.load_state_dict(archive["agent"])
    normalizer = RunningNormalizer(policy.obs_dim)
    normalizer.load_state_dict(archive["normalizer"])
    return Agent(policy, normalizer, config, int(archive["iteration"]))


def load_herd(path: str | os.PathLike[str]) -> list[GaussianMLPPolicy]:
    """The trained adversaries of a run (for cross-validation)."""
    archive = load_checkpoint(path)
    herd = []
    for state in archive["herd"]:
        policy = build_policy(archive["config"], adversary=True)
        policy.load_state_dict(state)
        herd.append(policy)
    return herd
