"""The worker's live view: a child process, its port stored on the job row (fenced)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from server import jobqueue
from server.db import Database, upgrade
from server.models import Job
from server.settings import Settings
from tests.helpers.configs import tiny_config
from worker.context import JobContext
from worker.live.job import JobLiveView, NoLiveView, live_view
from worker.live.process import LiveProcess
from worker.live.view import LiveOptions
from worker.rl.trainer import HerdTrainer

TINY = tiny_config(iterations=2, checkpoint_interval=10)


@pytest.fixture
def ctx(tmp_path: Path) -> Iterator[JobContext]:
    settings = Settings(data_dir=tmp_path / "data", token="t" * 20)
    db = Database(settings.resolved_database_url)
    upgrade(db)
    jobqueue.enqueue(db, "train", TINY.to_dict())
    claimed = jobqueue.claim(db, "test", 60.0)
    assert claimed is not None
    yield JobContext(db, settings, settings.ensure_data_dir(), claimed[0], claimed[1])
    db.dispose()


def port_of(ctx: JobContext) -> int | None:
    with ctx.db.read() as s:
        job = s.get(Job, ctx.job.id)
        assert job is not None
        return job.live_port


@pytest.mark.promise(3)
def test_the_port_write_is_fenced(ctx: JobContext) -> None:
    jobqueue.set_live_port(ctx.db, ctx.lease, 4321)
    assert port_of(ctx) == 4321
    stale = jobqueue.Lease(ctx.job.id, ctx.lease.attempt, "other")
    with pytest.raises(jobqueue.LeaseLost):
        jobqueue.set_live_port(ctx.db, stale, None)
    assert port_of(ctx) == 4321


def test_no_live_view_when_it_is_off(ctx: JobContext) -> None:
    ctx.settings = ctx.settings.model_copy(update={"live_view": False})
    with live_view(ctx, object()) as live:
        assert isinstance(live, NoLiveView) and live.finish(Path("."), None) == []


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_the_child_process_serves_streams_saves_and_stops(ctx: JobContext, tmp_path: Path) -> None:
    options = LiveOptions(render_every=1, steps=10, fps=100.0)
    with HerdTrainer(TINY) as trainer:
        view = LiveProcess("Hopper-v5", trainer.m, "job 1", options)
        live = JobLiveView(ctx, view)
        try:
            port = view.wait_port()
            live.on_iteration(trainer.run_iteration().to_dict(), trainer)
            assert live.stored and port_of(ctx) == port
            page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
            assert page.status_code == 200 and "<title>Viser</title>" in page.text
            files = live.finish(tmp_path / "out", trainer)
        finally:
            view.close()
    assert [f.name for f in files] == ["rollout.mp4", "rollout.viser"]
    assert all(f.stat().st_size > 100 for f in files)
    assert not view.process.is_alive()
