"""The reproduction page is computed from the stored JSON: cells over seeds with their
intervals and raw returns, the paper beside, and Holm-corrected Welch tests."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.reproduction_report import write_report

NORM = {"normalization": "reference", "reference": 3234.3, "source": "D4RL, Hopper-v5"}


def _eval(method: str, seed: int, value: float) -> dict:
    entry = {"mean": value * 3234.3, "normalized_mean": value, "normalized_std": 0.0}
    disturbances = {row: dict(entry) for row in ("none", "action_noise", "worst_adversary")}
    disturbances["action_noise"]["noise_std"] = 0.1
    return {
        "format": "rolah-evaluation",
        "env_id": "Hopper-v5",
        "method": method,
        "optimizer": "trpo",
        "train_seed": seed,
        "disturbances": disturbances,
        "grid": None,
        "wall_time_s": 60.0,
        "normalization": NORM,
    }


def _cross(method: str, source: str, seed: int, value: float) -> dict:
    cross = {
        "normalized_mean": value,
        "normalized_std": 0.0,
        "mean": value,
        "source_method": source,
    }
    return {**_eval(method, seed, value), "disturbances": {"cross_herd": cross}}


PROTOCOL = {
    "train": {
        "iterations": 100,
        "batch_size": 4000,
        "adversary_batch_size": 1000,
        "herd_size": 10,
        "worst_k": 3,
        "hidden_sizes": "256,256,256",
        "max_force": 100.0,
        "adv_fraction": 0.25,
    },
    "evaluate": {
        "grid": "none",
        "episodes": 2,
        "worst_adversary_seeds": 5,
        "worst_adversary_iterations": 30,
        "worst_adversary_batch_size": 2000,
    },
    "cross": {"episodes": 3},
}


def test_cells_are_mean_and_interval_over_seeds_beside_the_papers(tmp_path: Path) -> None:
    env = tmp_path / "results" / "Hopper-v5"
    env.mkdir(parents=True)
    (env / "protocol.json").write_text(json.dumps(PROTOCOL))
    for seed, (rolah, none) in enumerate([(0.6, 0.2), (0.8, 0.4)]):
        (env / f"rolah-seed{seed}.eval.json").write_text(json.dumps(_eval("rolah", seed, rolah)))
        (env / f"none-seed{seed}.eval.json").write_text(json.dumps(_eval("none", seed, none)))
        cross = _cross("none", "rolah", seed, none / 2)
        (env / f"none-seed{seed}.cross-rolah.json").write_text(json.dumps(cross))
    (env / "rolah-seed2.eval.json").write_text(json.dumps(_eval("rolah", 2, 0.0)))  # in progress
    started = tmp_path / "results" / "Walker2d-v5"  # a study just begun: its protocol only
    started.mkdir()
    (started / "protocol.json").write_text(json.dumps(PROTOCOL))
    doc = tmp_path / "reproduction.md"
    write_report(tmp_path / "results", doc)
    text = doc.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Hopper (No disturbance)"))
    # ROLAH: mean 0.7 over the two seeds (the best, in bold), +- t_{0.975,1} s / sqrt(2) =
    # 12.7062 x 0.1, raw 0.7 x 3234.3; the paper's 0.95 beside
    assert "**0.70 [-0.57, 1.97] (n=2), raw 2264** | 0.95 ± 0.01" in row
    assert "0.30 [-0.97, 1.57] (n=2), raw 970 | 0.78 ± 0.00" in row
    heading = "### Table 1: return under disturbances, normalized by the per-env reference score"
    assert f"{heading} R_ref (Hopper-v5 R_ref = 3234.3; D4RL)\n" in text
    assert "Seed 2 is in progress (evaluated so far: rolah; not shown)" in text
    assert "run --env Hopper-v5 --seeds 0 1 2\n" in text and "--env Walker2d" not in text
    walker = text[text.index("## Walker2d (Walker2d-v5)") :]
    assert walker.splitlines()[2] == "No seed is complete yet." and "| Walker2d" not in walker
    # Welch: t = 0.4 / sqrt(0.02/2 + 0.02/2) = 2.83, df = 2, p = 1 - t / sqrt(t^2 + 2) = 0.106;
    # Holm over the 3 rows' tests (the same p each): 3 x 0.1056 = 0.317
    assert (
        "ROLAH minus Baseline (0 adv) +0.40 (t = 2.83, df = 2.0, p = 0.106; "
        "not significant (p_adj = 0.317))" in text
    )
    assert "beyond the combined" not in text and "within the combined" not in text
    cross_row = next(line for line in text.splitlines() if line.startswith("| Baseline (0 adv) |"))
    assert "0.15 [-0.49, 0.79] (n=2)" in cross_row


def test_one_seed_prints_no_spread_and_judges_no_difference(tmp_path: Path) -> None:
    """An env with one complete seed (Walker2d here) shows means only: a within-run std over
    episodes is not a spread over seeds, and no difference is tested."""
    env = tmp_path / "results" / "Walker2d-v5"
    env.mkdir(parents=True)
    (env / "protocol.json").write_text(json.dumps(PROTOCOL))
    for method, value in (("rolah", 0.6), ("none", 0.2)):
        run = _eval(method, 0, value)
        run["env_id"] = "Walker2d-v5"
        source = "the agent's undisturbed mean return"
        run["normalization"] = {"normalization": "nominal", "reference": 2000.0, "source": source}
        run["disturbances"]["none"]["normalized_std"] = 0.3  # over episodes
        (env / f"{method}-seed0.eval.json").write_text(json.dumps(run))
    doc = tmp_path / "reproduction.md"
    write_report(tmp_path / "results", doc)
    text = doc.read_text()
    row = next(ln for ln in text.splitlines() if ln.startswith("| Walker2d (No disturbance)"))
    assert "**0.60 (n=1), raw 1941** | 0.84 ± 0.44" in row
    assert "0.20 (n=1), raw 647 | 0.85 ± 0.27" in row
    assert "ROLAH minus Baseline (0 adv) +0.40 (n = 1: not tested)" in text
    assert "normalized by each agent's nominal return (the agent's undisturbed mean" in text
    assert "p_adj" not in text.split("Computed from the cells above:")[1]
