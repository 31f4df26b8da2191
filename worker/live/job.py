"""The worker's side: a live view around a training job's loop, its port on the job row.

`live_view(ctx, trainer)` starts the live view's child process; once it has
reported its viser port, the port goes on the job row through
`jobqueue.set_live_port`, fenced like every other write of the job (job id,
attempt, lease token, running); it is cleared at the end. With `api_url` set (a worker
on another host than the API) the view also goes to the API through a tunnel the worker
opens (worker/live/tunnel.py), closed at the end too. `save_artifacts`
registers the last rollout's MP4 and .viser recording as the job's artifacts.
Neither may fail the job: a live view that cannot start (no OpenGL, say) is
logged and replaced by `NoLiveView`.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sqlalchemy.exc import OperationalError

from server import jobqueue
from worker.context import DiskFull, JobContext, register_artifacts

log = logging.getLogger("rolah.live")


class NoLiveView:
    """Stands in when the live view is off or could not start."""

    port: int | None = None

    def on_iteration(self, metrics: dict[str, Any], trainer: Any) -> None:
        return None

    def finish(self, out_dir: Path, trainer: Any | None = None) -> list[Path]:
        return []


class JobLiveView:
    """A LiveProcess whose port is stored on the job row as soon as it is known."""

    def __init__(self, ctx: JobContext, view: Any) -> None:
        self.ctx, self.view, self.stored = ctx, view, False
        self.tunnel: Any | None = None

    def on_iteration(self, metrics: dict[str, Any], trainer: Any) -> None:
        self.view.on_iteration(metrics, trainer)
        if not self.stored and self.view.poll_port() is not None:
            jobqueue.set_live_port(self.ctx.db, self.ctx.lease, self.view.port)
            self.stored = True
            log.info("job %s: live view on 127.0.0.1:%s", self.ctx.job.id, self.view.port)
            self.tunnel = _open_tunnel(self.ctx, self.view.port)

    def finish(self, out_dir: Path, trainer: Any | None = None) -> list[Path]:
        files: list[Path] = self.view.finish(out_dir, trainer)
        return files


def _open_tunnel(ctx: JobContext, port: int) -> Any | None:
    """The view's tunnel to the API when the worker has an api_url, else None."""
    if not ctx.settings.api_url:
        return None
    from worker.live.tunnel import LiveTunnel, read_token

    token = read_token(ctx.settings)
    if token is None:
        log.warning("job %s: no API token (ROLAH_TOKEN or the data dir's): no tunnel", ctx.job.id)
        return None
    return LiveTunnel(ctx.settings.api_url, token, ctx.lease, port).start()


def _start(ctx: JobContext, trainer: Any) -> Any:
    from worker.live.process import LiveProcess
    from worker.live.view import LiveOptions

    s = ctx.settings
    options = LiveOptions(render_every=s.live_render_every, steps=s.live_steps)
    title = f"job {ctx.job.id}" + (f": {ctx.job.name}" if ctx.job.name else "")
    return LiveProcess(trainer.config.env_id, trainer.m, title, options)


@contextlib.contextmanager
def live_view(ctx: JobContext, trainer: Any) -> Iterator[Any]:
    """The job's live view (or a NoLiveView), port stored while it runs."""
    if not ctx.settings.live_view:
        yield NoLiveView()
        return
    try:
        view = _start(ctx, trainer)
    except Exception as e:  # never fail a training job for its live view
        log.warning("job %s: no live view: %s", ctx.job.id, e)
        yield NoLiveView()
        return
    live = JobLiveView(ctx, view)
    try:
        yield live
    finally:
        if live.tunnel is not None:
            live.tunnel.close()
        if live.stored:
            with contextlib.suppress(jobqueue.LeaseLost, OperationalError):
                jobqueue.set_live_port(ctx.db, ctx.lease, None)
        view.close()


def save_artifacts(ctx: JobContext, view: Any, trainer: Any) -> int:
    """The last rollout as rollout.mp4 and rollout.viser, registered as artifacts."""
    out_dir = ctx.job_dir("artifacts", f"attempt-{ctx.lease.attempt}")
    try:
        written = view.finish(out_dir, trainer)
    except Exception as e:
        log.warning("job %s: live-view artifacts not written: %s", ctx.job.id, e)
        return 0
    if not written:
        return 0
    try:
        return register_artifacts(ctx, out_dir)
    except DiskFull as e:  # the training itself is done and checkpointed: keep it a success
        log.warning("job %s: live-view artifacts dropped: %s", ctx.job.id, e)
        return 0
