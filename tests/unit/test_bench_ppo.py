"""The PPO-against-SB3 benchmark (worker/rl/bench_ppo.py): real short runs and its statistics."""

from __future__ import annotations

from typing import Any

import pytest

from worker.rl import bench_ppo


def _run(who: str, seed: int, steps_per_s: float, curve: list[float | None]) -> dict[str, Any]:
    return {"who": who, "seed": seed, "steps_per_s": steps_per_s, "train_s": 1.0, "curve": curve}


def test_ours_at_sb3_settings() -> None:
    config = bench_ppo.ours_config(seed=3)
    assert (config.method, config.optimizer, config.num_procs) == ("none", "ppo", 1)
    assert (config.batch_size, config.envs_per_adversary, config.hidden_sizes) == (
        2048,
        1,
        (64, 64),
    )
    assert (config.ppo_minibatch, config.ppo_epochs, config.ppo_lr) == (64, 10, 3e-4)
    assert (config.gamma, config.gae_lambda, config.seed) == (0.99, 0.95, 3)
    assert config.iterations == 10


@pytest.mark.parametrize("raw_obs", [False, True])
def test_one_short_run_of_ours_records_its_curve(raw_obs: bool) -> None:
    record = bench_ppo.run_ours(seed=0, steps=2 * bench_ppo.N_STEPS, raw_obs=raw_obs)
    assert record["who"] == ("ours-raw-obs" if raw_obs else "ours")
    assert record["steps"] == 2 * bench_ppo.N_STEPS and len(record["curve"]) == 2
    assert record["steps_per_s"] == pytest.approx(record["steps"] / record["train_s"])
    assert 0.0 < record["update_s"] + record["collect_s"] < record["train_s"]
    assert all(r is not None and r > 0 for r in record["curve"])  # Hopper's episodes end fast


def test_raw_observations_change_the_run() -> None:
    plain = bench_ppo.run_ours(seed=0, steps=2 * bench_ppo.N_STEPS)
    raw = bench_ppo.run_ours(seed=0, steps=2 * bench_ppo.N_STEPS, raw_obs=True)
    assert plain["curve"][0] == raw["curve"][0]  # the first collection: no statistics yet
    assert plain["curve"][1] != raw["curve"][1]


@pytest.mark.skipif(not bench_ppo.sb3_installed(), reason="stable-baselines3 not installed")
def test_one_short_run_of_sb3_records_its_curve() -> None:
    record = bench_ppo.run_sb3(seed=0, steps=bench_ppo.N_STEPS)
    assert record["who"] == "sb3" and record["steps"] == bench_ppo.N_STEPS
    assert len(record["curve"]) == 1 and record["curve"][0] > 0


def test_throughput_is_the_median_of_the_pairs() -> None:
    runs = [
        _run("ours", 0, 300.0, []),
        _run("sb3", 0, 100.0, []),
        _run("ours", 1, 500.0, []),
        _run("sb3", 1, 100.0, []),
        _run("ours", 2, 400.0, []),
        _run("sb3", 2, 200.0, []),
    ]
    figures = bench_ppo.throughput(runs)
    assert figures["ppo_steps_per_s"] == 400.0 and figures["sb3_ppo_steps_per_s"] == 100.0
    assert figures["ppo_over_sb3"] == 3.0  # ratios 3, 5, 2
    assert "sb3_ppo_steps_per_s" not in bench_ppo.throughput(runs[0::2])


def test_curves_compare_per_collection_with_holm() -> None:
    ours: list[list[float | None]] = [[10.0, 50.0, None], [12.0, 52.0, 90.0], [11.0, 51.0, 91.0]]
    sb3: list[list[float | None]] = [[11.0, 20.0, 90.0], [10.0, 21.0, 91.0], [12.0, 19.0, 89.0]]
    runs = [_run("ours", i, 1.0, c) for i, c in enumerate(ours)]
    runs += [_run("sb3", i, 1.0, c) for i, c in enumerate(sb3)]
    rows = bench_ppo.compare_curves(runs)
    assert [r["collection"] for r in rows] == [1, 2, 3]
    assert rows[0]["ours"]["mean"] == pytest.approx(11.0) and rows[2]["ours"]["n"] == 2
    assert not rows[0]["significant"] and rows[1]["significant"]
    assert rows[1]["diff"]["mean"] == pytest.approx(31.0)
    assert rows[1]["diff"]["lower"] < 31.0 < rows[1]["diff"]["upper"]
    assert rows[1]["diff"]["p_holm"] >= rows[1]["diff"]["p"]
    summary = bench_ppo.compare_mean_return(runs)
    assert summary is not None and summary["ours"][0] == pytest.approx(30.0)
