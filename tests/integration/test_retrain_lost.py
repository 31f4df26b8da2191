"""benchmarks/retrain_lost.py: a lost run trained again at its own config, resumed across
sittings from the checkpoint carried in the export, and carried slimmed once finished."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from benchmarks.retrain_lost import carry, lost_runs, retrain
from tests.helpers.configs import tiny_config

pytestmark = pytest.mark.no_database  # files and processes only: one pass

RUN = "Hopper-v5/rolah-all-seed1"


def _export(tmp_path: Path) -> Path:
    export = tmp_path / "export"
    config = tiny_config("rolah-all", iterations=3, seed=1, checkpoint_interval=1)
    (export / "runs" / RUN).mkdir(parents=True)
    (export / "runs" / RUN / "config.json").write_text(json.dumps(config.to_dict()))
    return export


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["agent"]


def test_the_lost_runs_are_those_with_no_usable_original_or_replacement(tmp_path: Path) -> None:
    records = [
        {"env_id": "Hopper-v5", "run": "rolah-all-seed1", "status": "unverified"},
        {"env_id": "Hopper-v5", "run": "rolah-all-seed2", "status": "lost"},
        {"env_id": "Hopper-v5", "run": "none-seed1", "status": "lost"},
        {"env_id": "Hopper-v5", "run": "none-seed1.replacement", "status": "replacement"},
        {"env_id": "Hopper-v5", "run": "rarl-seed0", "status": "verified"},
        {"env_id": "Hopper-v5", "run": "rarl-seed0.replacement", "status": "lost"},
    ]
    (tmp_path / "restored.json").write_text(json.dumps(records))
    assert lost_runs(tmp_path) == ["Hopper-v5/rolah-all-seed1", "Hopper-v5/rolah-all-seed2"]


def test_a_retrain_resumes_from_the_carried_checkpoint_and_ends_where_one_sitting_does(
    tmp_path: Path,
) -> None:
    export = _export(tmp_path)
    whole, first, second = (tmp_path / n for n in ("whole", "first", "second"))
    assert retrain(export, whole, RUN) == 0  # one sitting, from scratch
    final = whole / f"{RUN}.replacement" / "checkpoints" / "iter-000003.pt"

    # a sitting stopped after iteration 1 carries it; the next machine has only the export
    assert retrain(export, first, RUN) == 0
    run = first / f"{RUN}.replacement"
    for late in ("iter-000002.pt", "iter-000003.pt"):
        (run / "checkpoints" / late).unlink()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    (run / "metrics.jsonl").write_text(lines[0] + "\n")
    carry(export, first, [RUN])
    carried = export / "runs" / f"{RUN}.replacement"
    assert [p.name for p in (carried / "checkpoints").iterdir()] == ["iter-000001.pt"]
    shutil.rmtree(first)

    assert retrain(export, second, RUN) == 1
    resumed = second / f"{RUN}.replacement"
    its = [
        json.loads(ln)["iteration"] for ln in (resumed / "metrics.jsonl").read_text().splitlines()
    ]
    assert its == [1, 2, 3]
    mine, one_sitting = _state(resumed / "checkpoints" / "iter-000003.pt"), _state(final)
    assert all(torch.equal(mine[k], one_sitting[k]) for k in one_sitting)

    carry(export, second, [RUN])  # finished: the final alone, slimmed
    slim = carried / "checkpoints" / "iter-000003.pt"
    assert [p.name for p in (carried / "checkpoints").iterdir()] == ["iter-000003.pt"]
    archive = torch.load(slim, map_location="cpu", weights_only=True)
    assert archive["slim"] is True and "herd_optimizers" not in archive
    assert slim.stat().st_size < final.stat().st_size / 2
