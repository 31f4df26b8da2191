"""`rolah worker`: a process that claims one job at a time, runs it and finishes it.

Loop: claim (lease) -> run through the RL core with a heartbeat thread
renewing the lease -> finish (succeeded / failed with the error / cancelled).
A cancel is seen within one iteration; a job that ignores it past
cancel_grace_s is marked cancelled and this process kills itself (`rolah
serve` starts a new worker). SIGTERM or SIGINT aborts the running iteration,
gives the job back to the queue (no crash counted) and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
import traceback
from types import FrameType
from typing import Any

from sqlalchemy.exc import OperationalError

from server import jobqueue
from server.db import Database, is_transient
from server.models import JobStatus, WorkerState
from server.settings import Settings, add_setting_flags, parse_command
from worker.context import Cancelled, JobContext, Stopping, retry_while_busy
from worker.jobs import run_job

log = logging.getLogger("rolah.worker")


class Interrupted(Exception):
    """Raised in the main thread by a stop signal during an interruptible stretch."""


class Runner:
    """One worker process: the claim loop plus its heartbeat thread."""

    def __init__(self, settings: Settings, worker_id: str | None = None) -> None:
        self.settings = settings
        self.root = settings.ensure_data_dir()
        self.db = Database(settings.resolved_database_url, settings.busy_timeout_ms)
        self.id = worker_id or f"{socket.gethostname()}-{os.getpid()}"
        self.stopping = threading.Event()
        self.current: JobContext | None = None
        self.jobs_done = 0
        self.last_reap = float("-inf")
        self.last_repair = float("-inf")
        self.last_drop = float("-inf")
        self.owns_signals = False
        """True once this runner handles the process's signals (it may then signal itself)."""

    # --- the main loop ------------------------------------------------------------------

    def run(self, *, once: bool = False, max_jobs: int | None = None) -> int:
        """Claim and run jobs until stopped; `once`: return when the queue is empty."""
        self._seen(WorkerState.idle)
        beat = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        beat.start()
        try:
            while not self.stopping.is_set():
                claimed = self._claim()
                if claimed is None:
                    if self._reap_if_due():
                        continue  # a lost worker's job is queued again: claim it
                    self._repair_reports()
                    self._drop_spared(idle=True)
                    if once:
                        break
                    self.stopping.wait(self.settings.poll_interval_s)
                    continue
                self.execute(*claimed)
                self._drop_spared()
                self.jobs_done += 1
                if max_jobs is not None and self.jobs_done >= max_jobs:
                    break
        finally:
            self.stopping.set()
            beat.join(timeout=5)
            self._seen(WorkerState.stopped)
            self.db.dispose()
        return 0

    def _reap_if_due(self) -> int:
        """Idle workers reap expired leases too (at most every reaper interval), so killed
        workers' jobs come back even with no API process running (docs/promises.md, promise 2)."""
        now = time.monotonic()
        if now - self.last_reap < self.settings.reaper_interval_s:
            return 0
        self.last_reap = now
        try:
            reaped = jobqueue.reap(self.db, lease_s=self.settings.lease_s)
        except OperationalError as e:  # busy: the next idle round tries again
            log.warning("reap: %s", e)
            return 0
        for r in reaped:
            log.warning("reaped job %s attempt %s -> %s", r.job_id, r.attempt, r.new_status)
        return sum(r.new_status == JobStatus.queued for r in reaped)

    def _drop_spared(self, idle: bool = False) -> None:
        """After each job, and idle at most every reaper interval: remove the checkpoints a
        train kept past keep_checkpoints for herd-gap points that have all ended (ran,
        cancelled or failed; jobqueue.drop_spared_checkpoints), rows first, then files."""
        now = time.monotonic()
        if idle and now - self.last_drop < self.settings.reaper_interval_s:
            return
        self.last_drop = now
        try:
            paths = jobqueue.drop_spared_checkpoints(self.db, self.settings.keep_checkpoints)
        except OperationalError as e:  # busy: the next round tries again
            log.warning("drop spared checkpoints: %s", e)
            return
        for path in paths:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.root / path)
        if paths:
            log.info("removed %d checkpoints no herd-gap point needs any more", len(paths))

    def _claim(self) -> tuple[jobqueue.Lease, Any] | None:
        try:
            return jobqueue.claim(self.db, self.id, self.settings.lease_s)
        except OperationalError as e:  # database busy past busy_timeout: try again later
            log.warning("claim: %s", e)
            return None

    def execute(self, lease: jobqueue.Lease, job: Any) -> None:
        """Run one claimed job to a final state (or give it back when stopping)."""
        ctx = JobContext(self.db, self.settings, self.root, lease, job)
        self.current = ctx
        self._seen(WorkerState.busy, job.id)
        log.info("job %s attempt %s: started", job.id, lease.attempt)
        try:
            self._finish(ctx, JobStatus.succeeded, result=run_job(ctx))
            if job.study_id is not None:
                self._refresh_report(int(job.study_id))
        except Cancelled:
            self._finish(ctx, JobStatus.cancelled, error="cancelled by request")
        except (Stopping, Interrupted):
            if ctx.cancel.is_set():
                self._finish(ctx, JobStatus.cancelled, error="cancelled by request")
            else:
                self._give_back(ctx)
        except jobqueue.LeaseLost as e:
            log.warning("job %s: %s; stopping it without further writes", job.id, e)
        except Exception as e:
            if is_transient(e):  # the database away past the retries: not the job's fault
                log.error("job %s: database unreachable (%s); giving the job back", job.id, e)
                self._give_back_if_possible(ctx)
                return
            # the job failed: record why, never retry a deterministic error
            log.error("job %s failed:\n%s", job.id, traceback.format_exc())
            self._finish(ctx, JobStatus.failed, error=f"{type(e).__name__}: {e}")
        finally:
            self.current = None
            self._seen(WorkerState.idle)

    def _refresh_report(self, study_id: int) -> None:
        """Regenerate a study's report (worker/study_report.py); a failure is logged, and an
        idle worker tries again (the report stays stale in the database until then)."""
        from worker.study_report import refresh_report

        try:
            refresh_report(self.db, self.root, study_id)
        except Exception:
            log.exception("study %s: report not regenerated", study_id)

    def _repair_reports(self) -> None:
        """Idle, at most every reaper interval: regenerate the reports that count fewer steps
        than have succeeded."""
        from server.studies import stale_reports

        now = time.monotonic()
        if now - self.last_repair < self.settings.reaper_interval_s:
            return
        self.last_repair = now
        try:
            stale = stale_reports(self.db)
        except OperationalError as e:
            log.warning("stale reports: %s", e)
            return
        for study_id in stale:
            self._refresh_report(study_id)

    def _finish(self, ctx: JobContext, status: JobStatus, **kw: Any) -> None:
        try:
            retry_while_busy(jobqueue.finish, self.db, ctx.lease, status, **kw)
            log.info("job %s: %s", ctx.lease.job_id, status)
        except jobqueue.LeaseLost as e:
            log.warning("job %s: cannot finish as %s: %s", ctx.lease.job_id, status, e)

    def _give_back_if_possible(self, ctx: JobContext) -> None:
        """Release the job; when even that fails, its lease runs out and the reaper re-queues
        it (a crash counted), never a failure of a job that did nothing wrong."""
        try:
            self._give_back(ctx)
        except OperationalError as e:
            log.warning("job %s: not given back (%s); its lease will expire", ctx.job.id, e)

    def _give_back(self, ctx: JobContext) -> None:
        with contextlib.suppress(jobqueue.LeaseLost):
            retry_while_busy(jobqueue.release, self.db, ctx.lease, f"worker {self.id} stopping")

    # --- heartbeat thread ---------------------------------------------------------------

    def _heartbeat_loop(self) -> None:
        period = self.settings.lease_s / 3
        cancel_seen: float | None = None
        while not self.stopping.wait(period):
            self._check_parent()
            ctx = self.current
            self._seen(WorkerState.busy if ctx else WorkerState.idle, ctx.job.id if ctx else None)
            if ctx is None:
                cancel_seen = None
                continue
            self._renew(ctx)
            if ctx.cancel.is_set():
                cancel_seen = cancel_seen or time.monotonic()
                self._enforce_cancel(ctx, time.monotonic() - cancel_seen)

    def _check_parent(self) -> None:
        """Under `rolah serve` (ROLAH_PARENT_PID): stop when the parent is gone."""
        parent = os.environ.get("ROLAH_PARENT_PID")
        if parent and parent.isdigit() and os.getppid() != int(parent):
            log.warning("worker %s: parent %s gone; stopping", self.id, parent)
            os.kill(os.getpid(), signal.SIGTERM)

    def _renew(self, ctx: JobContext) -> None:
        try:
            if jobqueue.heartbeat(self.db, ctx.lease, self.settings.lease_s):
                ctx.cancel.set()
        except jobqueue.LeaseLost:
            ctx.lost.set()
        except OperationalError as e:
            log.warning("heartbeat: %s", e)

    def _enforce_cancel(self, ctx: JobContext, waited: float) -> None:
        """The job ignores its cancel flag: interrupt it, then kill this process."""
        if waited >= self.settings.cancel_grace_s:
            log.error("job %s ignored its cancel for %.0f s: stopping it", ctx.job.id, waited)
            self._finish(ctx, JobStatus.cancelled, error="cancelled by request (forced stop)")
            ctx.lost.set()  # any later write of the job is refused anyway
            if self.owns_signals:
                os.kill(os.getpid(), signal.SIGKILL)
        elif waited >= self.settings.cancel_grace_s / 2 and ctx.interruptible and self.owns_signals:
            os.kill(os.getpid(), signal.SIGUSR1)

    def _seen(self, state: WorkerState, job_id: int | None = None) -> None:
        try:
            jobqueue.worker_seen(
                self.db,
                self.id,
                hostname=socket.gethostname(),
                pid=os.getpid(),
                state=state,
                job_id=job_id,
            )
        except OperationalError as e:
            log.warning("worker heartbeat: %s", e)

    # --- signals ------------------------------------------------------------------------

    def install_signal_handlers(self) -> None:
        self.owns_signals = True
        signal.signal(signal.SIGTERM, self._on_stop_signal)
        signal.signal(signal.SIGINT, self._on_stop_signal)
        signal.signal(signal.SIGUSR1, self._on_interrupt_signal)

    def _on_stop_signal(self, signum: int, _frame: FrameType | None) -> None:
        log.info("worker %s: signal %s, stopping", self.id, signum)
        self.stopping.set()
        ctx = self.current
        if ctx is not None:
            ctx.stop.set()
            if ctx.interruptible:
                ctx.interruptible = False
                raise Interrupted()

    def _on_interrupt_signal(self, _signum: int, _frame: FrameType | None) -> None:
        ctx = self.current
        if ctx is not None and ctx.interruptible:
            ctx.interruptible = False
            raise Interrupted()


# --- command line -----------------------------------------------------------------------

FLAGS: dict[str, str] = {}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rolah worker", description="Claim and run queued jobs, one at a time."
    )
    fields = ["data_dir", "database_url", "lease_s", "poll_interval_s", "cancel_grace_s"]
    more = ["keep_checkpoints", "data_quota_mb", "worker_cores", "api_url"]
    FLAGS.update(add_setting_flags(p, [*fields, *more]))
    p.add_argument("--worker-id", help="name of this worker (default HOST-PID)")
    p.add_argument("--once", action="store_true", help="exit when the queue is empty")
    p.add_argument("--max-jobs", type=int, help="exit after this many jobs")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: list[str]) -> int:
    p = parser()
    parsed = parse_command(p, argv, FLAGS)
    if isinstance(parsed, int):
        return parsed
    args, settings = parsed
    if args.max_jobs is not None and args.max_jobs < 1:
        print(f"{p.prog}: error: --max-jobs: must be at least 1", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s [worker %(process)d] %(message)s"
    )
    runner = Runner(settings, args.worker_id)
    runner.install_signal_handlers()
    return runner.run(once=args.once, max_jobs=args.max_jobs)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
