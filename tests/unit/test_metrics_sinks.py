"""`rolah train` writes metrics.csv and TensorBoard event files beside metrics.jsonl.

Read back with tensorboard's own EventAccumulator (what `tensorboard --logdir`
loads), the scalars equal metrics.jsonl's values per iteration; a resumed run
has each iteration once in the CSV and in the events.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from worker.rl import cli_train
from worker.rl.metrics_sinks import read_csv, scalars

TINY_FLAGS = [
    "--herd-size", "2", "--worst-k", "1", "--batch-size", "200",
    "--adversary-batch-size", "100", "--envs-per-adversary", "2", "--horizon", "100",
    "--hidden-sizes", "16,16", "--num-procs", "1", "--no-progress",
]  # fmt: skip


def train(run: Path, iterations: int, *flags: str) -> None:
    argv = [*TINY_FLAGS, "--iterations", str(iterations), "--out", str(run), *flags]
    assert cli_train.main(argv) == 0


def jsonl(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def events(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of the run dir's event files: (step, value) in file order.

    The files are read in the order they were written: TensorBoard sorts them by name,
    events.out.tfevents.<seconds>.<host>.<pid>.<writer number>, and in one process (this
    suite) the writer number passes 9 -> 10 in the same second, which sorts ".10" first."""

    def written(f: Path) -> tuple[int, int]:
        parts = f.name.split(".")
        return int(parts[3]), int(parts[-1])

    ordered = run.parent / f"{run.name}-events-in-order"
    ordered.mkdir(exist_ok=True)
    for i, f in enumerate(sorted(run.glob("events.out.tfevents.*"), key=written)):
        shutil.copy(f, ordered / f"events.out.tfevents.{i:06d}.x")
    acc = EventAccumulator(str(ordered), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def assert_files_match(run: Path, records: list[dict]) -> None:
    iterations = [r["iteration"] for r in records]
    assert iterations == list(range(1, len(records) + 1))
    read = events(run)
    expected = {tag for r in records for tag in scalars(r)} - {"iteration"}
    assert set(read) == expected
    for tag, points in read.items():
        want = [(r["iteration"], scalars(r)[tag]) for r in records if tag in scalars(r)]
        assert [s for s, _ in points] == [s for s, _ in want], tag  # each step once
        np.testing.assert_array_equal(
            np.array([v for _, v in points], dtype=np.float32),
            np.array([v for _, v in want], dtype=np.float32),
            err_msg=tag,
        )
    columns, rows = read_csv(run / "metrics.csv")
    assert columns[0] == "iteration" and set(columns) == expected | {"iteration"}
    assert [int(row["iteration"]) for row in rows] == iterations
    for row, record in zip(rows, records, strict=True):
        flat = scalars(record)
        assert {k: float(v) for k, v in row.items() if v != ""} == flat


def test_scalars_flatten_dicts_and_lists_and_keep_only_numbers() -> None:
    record = {
        "iteration": 3,
        "herd": {"spread": 0.5, "same_worst_k": True, "inner": {"x": 2}},
        "adversary_returns": [1.5, 2.5],
        "adversary_return_errors": [None, 0.1],
        "agent_batch": "fresh",
        "undisturbed_return": None,
    }
    assert scalars(record) == {
        "iteration": 3.0,
        "herd/spread": 0.5,
        "herd/same_worst_k": 1.0,
        "herd/inner/x": 2.0,
        "adversary_returns/0": 1.5,
        "adversary_returns/1": 2.5,
        "adversary_return_errors/1": 0.1,
    }


def test_a_run_dir_has_the_jsonl_values_as_tensorboard_scalars_and_csv(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(run, 3)
    records = jsonl(run)
    assert {"undisturbed_return", "worst_k_mean", "herd/spread"} <= set(events(run))
    assert_files_match(run, records)


def test_a_resumed_run_has_each_iteration_once(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(run, 3, "--checkpoint-interval", "2")  # checkpoints at 2 and 3
    (run / "checkpoints" / "iter-000003.pt").unlink()  # as if killed before iteration 3's
    before = jsonl(run)
    assert [r["iteration"] for r in before] == [1, 2, 3]
    train(run, 4, "--checkpoint-interval", "2", "--resume")  # replays 3, then 4
    records = jsonl(run)
    assert records[:2] == before[:2]
    assert len(list(run.glob("events.out.tfevents.*"))) == 2
    assert_files_match(run, records)
