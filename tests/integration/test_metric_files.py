"""A service train job writes metrics.csv and TensorBoard event files into its job dir.

The worker in process with the real RL core and SQLite: the files are read
back with tensorboard's EventAccumulator and compared with the API's metrics;
they are downloadable artifacts at the end; a re-claimed job has each
iteration once in them.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from server import jobqueue
from tests.helpers.api import submit_train
from worker.context import JobContext
from worker.jobs import save_checkpoint
from worker.metric_files import job_sinks
from worker.rl.config import TrainConfig
from worker.rl.metrics_sinks import read_csv, scalars
from worker.rl.trainer import HerdTrainer
from worker.runner import Runner


def scalar_events(folder: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def api_metrics(client, job_id: int) -> list[dict]:
    items = client.get(f"/api/v1/jobs/{job_id}/metrics?after=0").json()["items"]
    return [item["data"] for item in items]


TIMINGS = {"wall_time_s", "elapsed_s", "collect_s", "update_s"}


def assert_files_hold(
    folder: Path, records: list[dict], skip: frozenset[str] = frozenset()
) -> None:
    """Each record's scalars (but `skip`) once per tag, in iteration order, in the events
    and the CSV."""
    read = scalar_events(folder)
    for tag in ("undisturbed_return", "worst_k_mean", "herd/spread"):
        want = [(r["iteration"], scalars(r)[tag]) for r in records]
        assert [s for s, _ in read[tag]] == [s for s, _ in want]
        np.testing.assert_array_equal(
            np.array([v for _, v in read[tag]], dtype=np.float32),
            np.array([v for _, v in want], dtype=np.float32),
        )
    _, rows = read_csv(folder / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == [r["iteration"] for r in records]
    for row, record in zip(rows, records, strict=True):
        got = {k: float(v) for k, v in row.items() if v != "" and k not in skip}
        assert got == {k: v for k, v in scalars(record).items() if k not in skip}


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_train_job_writes_csv_and_events_and_registers_them(db, settings, client):
    job_id = submit_train(client)["id"]
    Runner(settings, "w1").run(once=True)
    assert client.get(f"/api/v1/jobs/{job_id}").json()["status"] == "succeeded"
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "metrics"
    records = api_metrics(client, job_id)
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    assert_files_hold(folder, records)
    artifacts = {a["name"]: a for a in client.get(f"/api/v1/jobs/{job_id}/artifacts").json()}
    events = [name for name in artifacts if name.startswith("events.out.tfevents.")]
    assert "metrics.csv" in artifacts and len(events) == 1
    r = client.get(artifacts["metrics.csv"]["download_url"])
    assert r.status_code == 200 and r.content == (folder / "metrics.csv").read_bytes()


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_a_reclaimed_job_has_each_iteration_once_in_its_files(db, settings, client):
    """Attempt 1 writes iterations 1-3 and checkpoints 2, then dies; attempt 2 resumes at 2."""
    job_id = submit_train(client)["id"]
    claimed = jobqueue.claim(db, "ghost", 60.0)
    assert claimed is not None
    lease, job = claimed
    ctx = JobContext(db, settings, settings.ensure_data_dir(), lease, job)
    config = TrainConfig.from_dict({**job.spec, "num_procs": 1})
    with HerdTrainer(config) as trainer, job_sinks(ctx, 0) as sinks:
        for _ in range(3):
            m = trainer.run_iteration().to_dict()
            jobqueue.record_metric(db, lease, m["iteration"], m)
            sinks.write(m)
            if m["iteration"] == 2:
                save_checkpoint(ctx, trainer.save_checkpoint, 2)
    time.sleep(1.1)  # event file names carry the second they were made in
    jobqueue.reap(db, now=time.time() + 120)  # the ghost's lease expires
    Runner(settings, "w2").run(once=True)
    job_row = client.get(f"/api/v1/jobs/{job_id}").json()
    assert job_row["status"] == "succeeded" and job_row["attempt"] == 2
    folder = settings.ensure_data_dir() / "jobs" / str(job_id) / "metrics"
    assert len(list(folder.glob("events.out.tfevents.*"))) == 2
    # The DB keeps attempt 1's row of iteration 3 (insert-or-ignore), the files the replay's:
    # a replay from checkpoint 2 learns the same numbers; only its timings differ.
    assert_files_hold(folder, api_metrics(client, job_id), skip=frozenset(TIMINGS))
