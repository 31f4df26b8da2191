"""The evaluation suite on real MuJoCo and the real engine: physics per cell, exact nominal
cells, recorded normalization, the worst adversary and cross-validation."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from worker.rl.checkpoint import Agent, build_policy, load_agent
from worker.rl.config import TrainConfig
from worker.rl.envs import Physics, build_model
from worker.rl.eval_spec import EvalSpec, parse_grid
from worker.rl.evaluation import evaluate_checkpoint, renormalized, run_grid
from worker.rl.evaluator import Evaluator, Normalization, make_normalization, score_adversaries
from worker.rl.networks import RunningNormalizer
from worker.rl.rollout import LocalEngine
from worker.rl.trainer import HerdTrainer
from worker.rl.trajectories import NO_ADVERSARY
from worker.rl.worst_adversary import WorstAdversaryTrainer, torch_threads


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A Hopper agent trained 10 iterations without adversary (about 20 s), as a checkpoint."""
    path = tmp_path_factory.mktemp("trained") / "iter-000010.pt"
    config = tiny_config(
        "none",
        iterations=10,
        batch_size=2000,
        envs_per_adversary=4,
        horizon=1000,
        hidden_sizes=(64, 64),
    )
    with torch_threads(1), HerdTrainer(config) as trainer:
        for _ in range(config.iterations):
            trainer.run_iteration()
        trainer.save_checkpoint(str(path))
    yield str(path)


def fresh_agent(**kw: Any) -> Agent:
    config = tiny_config(horizon=30, **kw)
    torch.manual_seed(0)
    policy = build_policy(config)
    return Agent(policy, RunningNormalizer(policy.obs_dim), config, 0)


@pytest.mark.parametrize("mass_body", [None, "foot"])
def test_grid_coefficients_reach_the_model_each_cell_runs_on(mass_body: str | None) -> None:
    body = f",mass-body={mass_body}" if mass_body else ""
    grid = parse_grid("mass=0.5:1.5:3,friction=0.8:1.2:2" + body)
    assert grid is not None
    ev = Evaluator(fresh_agent(), EvalSpec.from_dict({"episodes": 2, "grid": None}))
    assert isinstance(ev.engine, LocalEngine)
    local = ev.engine.envs
    seen: list[mujoco.MjModel] = []
    new_slot = local._new_slot

    def spy(seed: int, env_id: int, physics: Physics):  # type: ignore[no-untyped-def]
        slot = new_slot(seed, env_id, physics)
        seen.append(slot.model)
        return slot

    local._new_slot = spy  # type: ignore[method-assign]
    try:
        out = run_grid(ev, grid, make_norm())
    finally:
        ev.close()
    base = build_model("Hopper-v5")
    cells = [c for c in grid.cells() for _ in range(2)]
    assert len(seen) == len(cells) == 12
    scaled = (
        np.arange(1, base.nbody)
        if mass_body is None
        else [mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_BODY, mass_body)]
    )
    for model, (mass, friction) in zip(seen, cells, strict=True):
        expected = base.body_mass.copy()
        expected[scaled] *= mass
        np.testing.assert_array_equal(model.body_mass, expected)
        inertia = base.body_inertia.copy()
        inertia[scaled] *= mass
        np.testing.assert_array_equal(model.body_inertia, inertia)
        np.testing.assert_array_equal(model.geom_friction, base.geom_friction * friction)
    assert np.asarray(out["returns"]).shape == (2, 3)  # (friction rows, mass columns)


def make_norm() -> Normalization:
    return make_normalization("reference", "Hopper-v5", 0.0)


def test_a_coefficient_of_one_reproduces_the_nominal_return_exactly(trained: str) -> None:
    spec = EvalSpec.from_dict({"episodes": 3, "grid": None, "seed": 7})
    grid = parse_grid("mass=0.8:1.2:3,friction=0.9:1.0:2")
    assert grid is not None
    ev = Evaluator(load_agent(trained), spec)
    try:
        nominal = ev.episodes(np.full(3, NO_ADVERSARY))
        out = run_grid(ev, grid, make_norm())
    finally:
        ev.close()
    cells = np.asarray(out["episode_returns"])  # (friction, mass, episodes)
    assert cells[1, 1].tolist() == nominal.tolist()  # friction 1.0, mass 1.0: bit for bit
    assert not np.array_equal(cells[0, 0], nominal)  # another cell: other physics
    assert not np.array_equal(cells[1, 0], nominal)


def test_normalization_is_applied_as_recorded(trained: str, tmp_path: Path) -> None:
    spec = {
        "episodes": 2,
        "grid": "mass=0.9:1.1:2,friction=1.0",
        "noise": 0.2,
        "worst_adversary_seeds": 1,
        "worst_adversary_iterations": 1,
        "worst_adversary_batch_size": 200,
        "horizon": 200,
    }
    for kind in ("reference", "nominal"):
        out = tmp_path / kind
        calls: list[tuple[float, str]] = []
        results = evaluate_checkpoint(
            trained,
            {**spec, "normalization": kind},
            str(out),
            lambda f, m: calls.append((f, m)),  # noqa: B023
        )
        ref = 3234.3 if kind == "reference" else results["disturbances"]["none"]["mean"]
        assert results["normalization"]["normalization"] == kind
        assert results["normalization"]["reference"] == ref
        entries = [*results["disturbances"].values(), results["grid"]]
        assert set(results["disturbances"]) == {
            "none",
            "action_noise",
            "random_adversary",
            "worst_adversary",
        }
        for entry in entries:
            assert entry["normalization"] == kind and entry["reference"] == ref
        for entry in results["disturbances"].values():
            assert entry["normalized_mean"] == pytest.approx(entry["mean"] / ref, rel=1e-12)
            assert entry["normalized_std"] == pytest.approx(entry["std"] / ref, rel=1e-12)
        grid = results["grid"]
        np.testing.assert_allclose(grid["normalized"], np.asarray(grid["returns"]) / ref)
        on_disk = json.loads((out / "results.json").read_text())
        assert on_disk["normalization"] == results["normalization"]
        assert on_disk["grid"]["normalized"] == grid["normalized"]
        assert results["files"] == [
            "results.json",
            "heatmap.png",
            "histogram.png",
            "worst_adversary.png",
            "worst_adversary.pt",
        ]
        assert results["herd_gap"]["value"] is None  # no herd of its own
        for png in ("heatmap.png", "histogram.png", "worst_adversary.png"):
            assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        fractions = [f for f, _ in calls]
        assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert results["disturbances"]["none"]["normalized_mean"] == 1.0


def test_worst_adversary_training_lowers_the_agents_return(trained: str) -> None:
    # 1,000 N: this briefly trained agent barely notices 50 N on its torso
    spec = EvalSpec.from_dict({"episodes": 4, "grid": None, "force_bound": 1000.0})
    ev = Evaluator(load_agent(trained), spec)
    try:
        undisturbed = ev.episodes(np.full(4, NO_ADVERSARY)).mean()
        trainer = WorstAdversaryTrainer(ev, n_seeds=2, batch_size=1000)
        before = score_adversaries(ev, trainer.weights(), 2)
        with torch_threads(1):
            for _ in range(6):
                trainer.iteration()
        after = score_adversaries(ev, trainer.weights(), 2)
        deterministic = trainer.final_returns()
    finally:
        ev.close()
    assert deterministic.shape == (2, 4)
    assert deterministic.mean(axis=1).tolist() == after["deterministic_returns"]
    assert max(after["returns"]) < min(before["returns"])
    assert max(after["returns"]) < 0.5 * undisturbed
    assert all(len(c) == 6 for c in trainer.curves)
    assert trainer.stopped == [None, None]  # 6 < worst_adversary_min_iterations


def test_cross_herd_takes_the_herds_worst_member(trained: str, tmp_path: Path) -> None:
    config = tiny_config(
        herd_size=3,
        envs_per_adversary=4,
        horizon=1000,
        hidden_sizes=(64, 64),
        max_force=40.0,
        adv_fraction=0.25,
    )
    with HerdTrainer(config) as other:
        other.normalizer.update(np.random.default_rng(0).normal(size=(100, 11)))
        other.save_checkpoint(str(tmp_path / "other.pt"))
    spec = {"episodes": 2, "grid": None, "noise": 0.0, "random_adversary": False}
    results = evaluate_checkpoint(
        trained, {**spec, "cross_herd": str(tmp_path / "other.pt")}, str(tmp_path / "out")
    )
    cross = results["disturbances"]["cross_herd"]
    assert len(cross["members"]) == 3
    assert cross["worst_member"] == int(np.argmin(cross["members"]))
    assert cross["mean"] == pytest.approx(min(cross["members"]))
    assert cross["force_bound"] == 10.0  # the other run's bound: 40 * 0.25
    assert cross["source_method"] == "rolah" and cross["herd_size"] == 3
    lower = np.minimum(cross["deterministic_members"], cross["stochastic_members"])
    np.testing.assert_allclose(cross["members"], lower)  # each member scored as the worst is
    assert "own_herd" not in results["disturbances"]  # a method-none run has no herd


def test_a_herd_reads_another_normalizer_through_its_first_layer() -> None:
    rng = np.random.default_rng(1)
    src, dst = RunningNormalizer(11), RunningNormalizer(11)
    src.update(rng.normal(0.5, 2.0, size=(500, 11)))
    dst.update(rng.normal(-0.3, 0.5, size=(500, 11)))
    policy = build_policy(TrainConfig(hidden_sizes=(8,)), adversary=True)
    obs = rng.normal(size=(20, 11))
    moved = renormalized(policy, src, dst)
    with torch.no_grad():
        want = policy.mean(torch.from_numpy(src.normalize(obs)))
        got = moved.mean(torch.from_numpy(dst.normalize(obs)))
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
