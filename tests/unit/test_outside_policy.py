"""Outside policies (worker/rl/outside_policy.py): the SB3 loader acts as SB3's own predict,
ONNX and TorchScript as their modules, malformed files are refused by name without running
anything, and through the suite an outside policy's numbers equal a checkpoint's."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from tests.helpers.outside import (
    export_onnx,
    export_torchscript,
    malformed_sb3,
    sb3_ppo,
    small_mlp,
    with_members,
)
from worker.rl.batches import torch_threads
from worker.rl.checkpoint import load_agent
from worker.rl.envs import ENV_SPECS, Task
from worker.rl.eval_spec import SpecError
from worker.rl.evaluation import evaluate_checkpoint, evaluate_policy
from worker.rl.outside_policy import (
    ENV_DIMS,
    OBS_NORM_MEMBER,
    PolicyError,
    load_policy,
    load_policy_file,
    obs_norm_from_vecnormalize,
)
from worker.rl.trainer import HerdTrainer


def observations(n: int = 64, seed: int = 0) -> np.ndarray:
    """Hopper observations of several scales (some beyond the clip of a normalizer)."""
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, 11)) * rng.choice([0.1, 1.0, 5.0], (n, 1))).astype(np.float32)


def test_env_dims_are_the_tasks_own() -> None:
    for env_id, (obs_dim, act_dim) in ENV_DIMS.items():
        task = Task(ENV_SPECS[env_id])
        assert (task.obs_dim, task.nu) == (obs_dim, act_dim)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"net_arch": {"pi": [8, 12], "vf": [4]}, "activation_fn": torch.nn.ReLU}],
    ids=["tanh-16-16", "relu-pi-8-12"],
)
def test_sb3_actions_equal_sb3s_own_deterministic_predict(tmp_path: Path, kwargs: Any) -> None:
    model = sb3_ppo(steps=512, **kwargs)
    model.save(tmp_path / "ppo.zip")
    policy = load_policy_file(str(tmp_path / "ppo.zip"), "sb3", "Hopper-v5")
    obs = observations()
    expected, _ = model.predict(obs, deterministic=True)  # SB3 clips to the action space
    np.testing.assert_allclose(policy.act(obs), expected, rtol=0, atol=1e-6)
    assert policy.info["net_arch"] == (kwargs.get("net_arch", {}).get("pi") or [16, 16])


def test_sb3_with_vecnormalize_statistics_acts_as_sb3_on_normalized_observations(
    tmp_path: Path,
) -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Hopper-v5")]), norm_reward=False)
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(512)
    model.save(tmp_path / "ppo.zip")
    stats = obs_norm_from_vecnormalize(venv)
    obs = observations()
    expected, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    data = (tmp_path / "ppo.zip").read_bytes()
    inside = with_members(data, **{OBS_NORM_MEMBER.replace(".", "__"): json.dumps(stats).encode()})
    beside, within = (
        load_policy(data, "sb3", "Hopper-v5", stats),
        load_policy(inside, "sb3", "Hopper-v5"),
    )
    for policy in (beside, within):
        np.testing.assert_allclose(policy.act(obs), expected, rtol=0, atol=1e-5)
        assert policy.describe()["obs_norm"]["clip_obs"] == 10.0
    with pytest.raises(PolicyError, match="given twice"):
        load_policy(inside, "sb3", "Hopper-v5", stats)
    with pytest.raises(PolicyError, match="11 values"):
        load_policy(data, "sb3", "Hopper-v5", {"obs_mean": [0.0], "obs_var": [1.0]})


def test_onnx_and_torchscript_act_as_their_module(tmp_path: Path) -> None:
    mlp = small_mlp()
    obs = observations()
    with torch.no_grad():
        expected = mlp(torch.from_numpy(obs)).numpy()
    onnx = load_policy_file(str(export_onnx(mlp, 11, tmp_path / "p.onnx")), "onnx", "Hopper-v5")
    script = export_torchscript(mlp, tmp_path / "p.pt")
    ts = load_policy_file(str(script), "torchscript", "Hopper-v5")
    np.testing.assert_allclose(onnx.act_raw(obs), expected, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(ts.act_raw(obs), expected)
    assert onnx.info["opset"]


@pytest.fixture(scope="module")
def good_sb3(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("sb3") / "ppo.zip"
    sb3_ppo().save(path)
    return path.read_bytes()


@pytest.mark.parametrize(
    "case",
    [
        "not a zip",
        "no policy.pth",
        "data not JSON",
        "SAC",
        "pickled object",
        "weights of another net",
        "zip bomb",
    ],
)
def test_malformed_sb3_is_refused_by_name_and_runs_no_pickle(
    good_sb3: bytes, tmp_path: Path, case: str
) -> None:
    marker = tmp_path / "exploited"
    data, words = malformed_sb3(good_sb3, marker)[case]
    with pytest.raises(PolicyError, match=words):
        load_policy(data, "sb3", "Hopper-v5")
    assert not marker.exists()


def test_sb3_for_another_env_and_bad_onnx_are_refused(good_sb3: bytes, tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match="maps 11 observations to 3 actions; the env has 17"):
        load_policy(good_sb3, "sb3", "Walker2d-v5")
    with pytest.raises(PolicyError, match="not a valid ONNX model"):
        load_policy(b"\x08\x07garbage" * 20, "onnx", "Hopper-v5")
    wide = export_onnx(small_mlp(11, 4), 11, tmp_path / "wide.onnx").read_bytes()
    with pytest.raises(PolicyError, match=r"shape \(3, 4\), expected \(3, 3\)"):
        load_policy(wide, "onnx", "Hopper-v5")
    other = export_onnx(small_mlp(17, 6), 17, tmp_path / "walker.onnx").read_bytes()
    with pytest.raises(PolicyError, match="does not run on a batch of 11-dim"):
        load_policy(other, "onnx", "Hopper-v5")
    with pytest.raises(PolicyError, match="format"):
        load_policy(other, "pickle", "Hopper-v5")
    with pytest.raises(PolicyError, match="empty"):
        load_policy(b"", "onnx", "Hopper-v5")


# --- through the suite -----------------------------------------------------------------------


class RolahAgentScript(torch.nn.Module):
    """A ROLAH agent as the engine runs it: its normalizer, then its tanh MLP (addmm on W^T)."""

    def __init__(self, path: str) -> None:
        super().__init__()
        agent = load_agent(path)
        mean, inv_std = agent.normalizer.scale()
        self.mean, self.inv_std = torch.from_numpy(mean), torch.from_numpy(inv_std)
        self.clip = float(agent.normalizer.clip)
        weights = agent.policy.mlp_weights()
        self.W = [torch.from_numpy(W) for W, _ in weights]
        self.b = [torch.from_numpy(b) for _, b in weights]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = torch.clamp((obs - self.mean) * self.inv_std, -self.clip, self.clip)
        for W, b in zip(self.W[:-1], self.b[:-1], strict=True):
            x = torch.tanh(torch.addmm(b, x, W))
        return torch.addmm(self.b[-1], x, self.W[-1])


@pytest.fixture(scope="module")
def rolah_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A tiny ROLAH run (herd of 2) after 2 iterations: an agent and a herd."""
    path = tmp_path_factory.mktemp("rolah") / "iter-000002.pt"
    with torch_threads(1), HerdTrainer(tiny_config(iterations=2)) as trainer:
        for _ in range(2):
            trainer.run_iteration()
        trainer.save_checkpoint(str(path))
    yield str(path)


SPEC = {
    "episodes": 2,
    "grid": "mass=0.8:1.2:2,friction=1.0",
    "noise": 0.1,
    "worst_adversary_seeds": 1,
    "worst_adversary_iterations": 2,
    "worst_adversary_min_iterations": 1,
    "worst_adversary_batch_size": 200,
    "horizon": 100,
    "own_herd": False,
}


def numbers(results: dict[str, Any]) -> dict[str, Any]:
    d = {k: dict(v) for k, v in results["disturbances"].items()}
    d.get("cross_herd", {}).pop("source", None)
    return {"disturbances": d, "grid": results["grid"]}


def assert_close(a: Any, b: Any, rtol: float = 1e-6) -> None:
    """Equal structure and non-numbers; numbers within rtol (relative) of each other."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            assert_close(a[k], b[k], rtol)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_close(x, y, rtol)
    elif isinstance(a, float) and not isinstance(a, bool):
        assert a == pytest.approx(b, rel=rtol, abs=1e-9)
    else:
        assert a == b


def test_a_rolah_agent_as_torchscript_gives_its_checkpoints_numbers(
    rolah_checkpoint: str, tmp_path: Path
) -> None:
    script = torch.jit.trace(RolahAgentScript(rolah_checkpoint), torch.zeros(4, 11))
    script.save(str(tmp_path / "agent.pt"))
    policy = load_policy_file(str(tmp_path / "agent.pt"), "torchscript", "Hopper-v5")
    spec = {**SPEC, "cross_herd": rolah_checkpoint}
    ours = evaluate_policy(policy, str(tmp_path / "agent.pt"), spec, str(tmp_path / "outside"))
    theirs = evaluate_checkpoint(rolah_checkpoint, spec, str(tmp_path / "checkpoint"))
    # the tiny run's config is the env's default but for the horizon it trained with, and the
    # worst adversary's network (the config's hidden sizes): compare what both share. Not
    # bit for bit: the traced module's addmm and tanh differ from eager's in the last bits
    # on some CPUs (an AVX-512 EPYC), the same graph and inputs notwithstanding
    for name in ("none", "action_noise", "random_adversary", "cross_herd"):
        a, b = numbers(ours)["disturbances"][name], numbers(theirs)["disturbances"][name]
        assert_close(a, b)
    assert_close(ours["grid"]["returns"], theirs["grid"]["returns"])
    assert ours["method"] == "torchscript" and ours["policy"]["format"] == "torchscript"
    assert ours["disturbances"]["cross_herd"]["herd_size"] == 2
    assert len(ours["disturbances"]["worst_adversary"]["seed_returns"]) == 1
    saved = json.loads((tmp_path / "outside" / "results.json").read_text())
    assert saved["policy"]["sha256"] == policy.sha256 and saved["iteration"] is None


def test_own_herd_is_refused_for_an_outside_policy(tmp_path: Path) -> None:
    path = export_onnx(small_mlp(), 11, tmp_path / "p.onnx")
    policy = load_policy_file(str(path), "onnx", "Hopper-v5")
    with pytest.raises(SpecError, match="no herd of its own") as err:
        evaluate_policy(policy, str(path), {**SPEC, "own_herd": True}, str(tmp_path / "o"))
    assert err.value.key == "own_herd"
    assert not (tmp_path / "o").exists()


def test_an_outside_policy_pickles_without_its_runtime(tmp_path: Path) -> None:
    """Rollout processes get the bytes and rebuild the session (num_procs > 1)."""
    import pickle

    path = export_onnx(small_mlp(), 11, tmp_path / "p.onnx")
    policy = load_policy_file(str(path), "onnx", "Hopper-v5")
    copy = pickle.loads(pickle.dumps(policy))
    obs = observations(8)
    np.testing.assert_array_equal(copy.act_raw(obs), policy.act_raw(obs))
