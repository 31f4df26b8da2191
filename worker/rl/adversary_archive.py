"""One trained adversary as a file of its own: the evaluation's worst adversary
(`worst_adversary.pt` beside results.json), loadable as the gymnasium env's adversary.

    {"format": "rolah-adversary", "version": 1, "env_id", "bodies", "force_bound",
     "hidden_sizes", "policy": state_dict, "normalizer": RunningNormalizer state,
     "source": what it was trained against (JSON text)}

It acts on observations normalized by `normalizer` (the agent's, as it trained), with its
mean action in [-1, 1] per axis, scaled to `force_bound` by the env. Written atomically,
read with `torch.load(weights_only=True)` only.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import torch

from worker.rl.checkpoint import CheckpointError, atomic_save, system_info
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer

FORMAT = "rolah-adversary"
VERSION = 1


@dataclass
class AdversaryArchive:
    env_id: str
    bodies: tuple[str, ...]
    force_bound: float
    policy: GaussianMLPPolicy
    normalizer: RunningNormalizer
    source: dict[str, Any]


def save_adversary(path: str | os.PathLike[str], a: AdversaryArchive) -> None:
    atomic_save(
        path,
        {
            "format": FORMAT,
            "version": VERSION,
            "system": system_info(),
            "env_id": a.env_id,
            "bodies": list(a.bodies),
            "force_bound": float(a.force_bound),
            "hidden_sizes": list(a.policy.hidden_sizes),
            "obs_dim": a.policy.obs_dim,
            "act_dim": a.policy.act_dim,
            "policy": a.policy.state_dict(),
            "normalizer": a.normalizer.state_dict(),
            "source": json.dumps(a.source),
        },
    )


def is_adversary_archive(archive: Any) -> bool:
    return isinstance(archive, dict) and archive.get("format") == FORMAT


def load_adversary(path: str | os.PathLike[str]) -> AdversaryArchive:
    try:
        archive = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign or torn files
        raise CheckpointError(f"{path}: not a loadable file ({type(exc).__name__})") from exc
    if not is_adversary_archive(archive):
        raise CheckpointError(f"{path}: not a ROLAH adversary archive")
    if archive.get("version") != VERSION:
        raise CheckpointError(f"{path}: adversary archive version {archive.get('version')}")
    return from_archive(archive)


def from_archive(archive: dict[str, Any]) -> AdversaryArchive:
    policy = GaussianMLPPolicy(
        int(archive["obs_dim"]), int(archive["act_dim"]), tuple(archive["hidden_sizes"])
    )
    policy.load_state_dict(archive["policy"])
    normalizer = RunningNormalizer(policy.obs_dim)
    normalizer.load_state_dict(archive["normalizer"])
    return AdversaryArchive(
        env_id=str(archive["env_id"]),
        bodies=tuple(archive["bodies"]),
        force_bound=float(archive["force_bound"]),
        policy=policy,
        normalizer=normalizer,
        source=json.loads(archive["source"]),
    )
