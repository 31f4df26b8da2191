"""Outside policies for the tests: small SB3 PPO models, ONNX and TorchScript exports,
and malformed files (each with the words its refusal must contain)."""

from __future__ import annotations

import io
import json
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

HOPPER_OBS, HOPPER_ACT = 11, 3


def sb3_ppo(env_id: str = "Hopper-v5", steps: int = 0, seed: int = 0, **policy_kwargs: Any) -> Any:
    """An SB3 PPO on gymnasium's env (MlpPolicy, [16, 16] by default), trained `steps` steps."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    kwargs = {"net_arch": [16, 16], **policy_kwargs}
    env = gym.make(env_id)
    with torch.random.fork_rng():
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=512,
            batch_size=128,
            n_epochs=2,
            seed=seed,
            policy_kwargs=kwargs,
            device="cpu",
        )
        if steps:
            model.learn(steps)
    return model


class _Actor(torch.nn.Module):
    """An SB3 ActorCriticPolicy's deterministic action: action_net(policy_net(obs))."""

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.policy_net = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_net(self.policy_net(obs))


def sb3_actor_module(model: Any) -> torch.nn.Module:
    return _Actor(model.policy).eval()


def export_onnx(module: torch.nn.Module, obs_dim: int, path: Path) -> Path:
    """torch.onnx's legacy (TorchScript-based) exporter, batch axis dynamic: it needs no
    onnxscript, which the interop extra does not install."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (torch.zeros(1, obs_dim),),
            str(path),
            dynamo=False,
            input_names=["obs"],
            output_names=["action"],
            dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
        )
    return path


def export_torchscript(module: torch.nn.Module, path: Path) -> Path:
    torch.jit.script(module).save(str(path))
    return path


def small_mlp(obs_dim: int = HOPPER_OBS, act_dim: int = HOPPER_ACT, seed: int = 0) -> Any:
    torch.manual_seed(seed)
    return torch.nn.Sequential(
        torch.nn.Linear(obs_dim, 16), torch.nn.Tanh(), torch.nn.Linear(16, act_dim)
    ).eval()


def zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def with_members(sb3_zip: bytes, **changes: bytes | None) -> bytes:
    """The zip with members replaced (bytes), added, or removed (None)."""
    with zipfile.ZipFile(io.BytesIO(sb3_zip)) as z:
        members = {n: z.read(n) for n in z.namelist()}
    for name, data in changes.items():
        name = name.replace("__", ".")
        if data is None:
            members.pop(name, None)
        else:
            members[name] = data
    return zip_bytes(members)


class Exploit:
    """Unpickled, it would create a file: a torch.load without weights_only would run it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> Any:
        return (Path.touch, (self.marker,))


def malformed_sb3(good: bytes, marker: Path) -> dict[str, tuple[bytes, str]]:
    """{case: (file bytes, words the refusal names)} from a good SB3 zip."""
    data = json.loads(zipfile.ZipFile(io.BytesIO(good)).read("data"))
    sac = {**data, "policy_class": {":type:": "x", "__init__": "<function SACPolicy.__init__>"}}
    pickled = io.BytesIO()
    torch.save({"log_std": Exploit(marker)}, pickled)
    wide = io.BytesIO()
    torch.save({"action_net.weight": torch.zeros(3, 5), "action_net.bias": torch.zeros(3)}, wide)
    return {
        "not a zip": (b"PK\x03\x04 this is no zip at all" * 10, "not a readable zip"),
        "no policy.pth": (with_members(good, policy__pth=None), "no 'policy.pth'"),
        "data not JSON": (with_members(good, data=b"\x80\x04pickle"), "data is not JSON"),
        "SAC": (with_members(good, data=json.dumps(sac).encode()), "SACPolicy"),
        "pickled object": (with_members(good, policy__pth=pickled.getvalue()), "weights_only"),
        "weights of another net": (with_members(good, policy__pth=wide.getvalue()), "action_net"),
        "zip bomb": (zip_bytes({"policy.pth": b"\0" * (65 * 2**20)}), "inflates beyond"),
    }
