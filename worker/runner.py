"""`rolah worker`: a process that claims one job at a time, runs it and finishes it.

Loop: claim (lease) -> run through the RL core with a heartbeat thread
renewing the lease -> finish (succeeded / failed with the error / cancelled).

A cancel or a stop (SIGTERM, SIGINT) is a request, never an exception thrown into
the job: it sets a flag the job checks at its safe points (`JobContext.check`:
between iterations, between an evaluation's stages), where it unwinds, cancelled
or given back to the queue (no crash counted). Raised into arbitrary code it
would land anywhere: inside a C extension's initialisation it comes out as that
extension's ImportError, a failure of the job, and leaves the interpreter broken.
A job that reaches no safe point in time (a long native call) is ended from
another thread: past cancel_grace_s it is marked cancelled, past stop_grace_s
after a stop it is given back, and the process exits at once (`rolah serve`
starts a new worker).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import traceback
from types import FrameType
from typing import Any, NoReturn

from sqlalchemy.exc import OperationalError

from server import jobqueue
from server.db import Database, is_transient
from server.models import JobStatus, WorkerState
from server.settings import Settings, add_setting_flags, parse_command
from worker.context import Cancelled, JobContext, Stopping, retry_while_busy
from worker.jobs import run_job
from worker.test_pause import install_test_pause

log = logging.getLogger("rolah.worker")


class Runner:
    """One worker process: the claim loop plus its heartbeat thread."""

    def __init__(self, settings: Settings, worker_id: str | None = None) -> None:
        self.settings = settings
        self.root = settings.ensure_data_dir()
        self.db = Database(settings.resolved_database_url, settings.busy_timeout_ms)
        self.id = worker_id or f"{socket.gethostname()}-{os.getpid()}"
        self.stopping = threading.Event()
        """Set on a stop: no new claim; the running job sees it through its `stop` flag."""
        self.done = threading.Event()
        """Set when the claim loop has ended: the heartbeat and the stopper threads end."""
        self.current: JobContext | None = None
        self.jobs_done = 0
        self.last_reap = float("-inf")
        self.last_repair = float("-inf")
        self.last_drop = float("-inf")
        self.owns_signals = False
        """True once this runner handles the process's signals (it may then exit by force)."""
        self._wake = -1
        """The write end of the pipe through which the signal handler wakes the stopper."""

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
            self.done.set()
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
        if self.stopping.is_set():  # a stop that came during the claim
            ctx.stop.set()
        self._seen(WorkerState.busy, job.id)
        log.info("job %s attempt %s: started", job.id, lease.attempt)
        try:
            self._finish(ctx, JobStatus.succeeded, result=run_job(ctx))
            if job.study_id is not None:
                self._refresh_report(int(job.study_id))
        except (Cancelled, Stopping):
            self._unwind(ctx)
        except jobqueue.LeaseLost as e:
            log.warning("job %s: %s; stopping it without further writes", job.id, e)
        except Exception as e:
            if is_transient(e):  # the database away past the retries: not the job's fault
                log.error("job %s: database unreachable (%s); giving the job back", job.id, e)
                self._give_back_if_possible(ctx)
                return
            if ctx.cancel.is_set() or ctx.stop.is_set():
                log.warning("job %s: %s raised once asked to stop: no failure", job.id, repr(e))
                self._unwind(ctx)
                return
            # the job failed: record why, never retry a deterministic error
            log.error("job %s failed:\n%s", job.id, traceback.format_exc())
            self._finish(ctx, JobStatus.failed, error=f"{type(e).__name__}: {e}")
        finally:
            self.current = None
            self._seen(WorkerState.idle)

    def _unwind(self, ctx: JobContext) -> None:
        """The job stopped at a safe point, or raised once asked to stop (whatever a stop
        makes a job raise is the stop's doing): cancelled, or back to the queue."""
        if ctx.cancel.is_set():
            self._finish(ctx, JobStatus.cancelled, error="cancelled by request")
        else:
            self._give_back(ctx)
            log.info("job %s: back to the queue (worker stopping)", ctx.job.id)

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
        """Renew the lease every lease_s / 3 until the claim loop ends (through a stop's
        grace too); a cancel the job ignores is forced at cancel_grace_s, to the beat."""
        period, wait = self.settings.lease_s / 3, self.settings.lease_s / 3
        cancel_seen: tuple[JobContext, float] | None = None
        while not self.done.wait(wait):
            self._check_parent()
            ctx, wait = self.current, period
            self._seen(WorkerState.busy if ctx else WorkerState.idle, ctx.job.id if ctx else None)
            if ctx is None:
                continue
            self._renew(ctx)
            if not ctx.cancel.is_set():
                continue
            if cancel_seen is None or cancel_seen[0] is not ctx:
                cancel_seen = (ctx, time.monotonic())
            left = cancel_seen[1] + self.settings.cancel_grace_s - time.monotonic()
            if left <= 0:
                self._force_cancel(ctx)
            wait = min(period, max(left, 0.05))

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

    def _force_cancel(self, ctx: JobContext) -> None:
        """The job reached no safe point within cancel_grace_s: mark it cancelled and, in a
        worker process, exit (an in-process runner's job is fenced out instead)."""
        grace = self.settings.cancel_grace_s
        log.error("job %s ignored its cancel for %.0f s: stopping it", ctx.job.id, grace)
        self._finish(ctx, JobStatus.cancelled, error="cancelled by request (forced stop)")
        ctx.lost.set()  # any later write of the job is refused anyway
        if self.owns_signals:
            self._exit_now()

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
        """SIGTERM and SIGINT ask for a stop. The handler only writes to a pipe (it runs
        between two bytecodes of the main thread, anywhere: it takes no lock and raises
        nothing); the stopper thread reads it and does the rest."""
        self.owns_signals = True
        wake_read, self._wake = os.pipe()
        threading.Thread(
            target=self._stopper, args=(wake_read,), name="stopper", daemon=True
        ).start()
        signal.signal(signal.SIGTERM, self._on_stop_signal)
        signal.signal(signal.SIGINT, self._on_stop_signal)

    def _on_stop_signal(self, signum: int, _frame: FrameType | None) -> None:
        os.write(self._wake, bytes([signum]))

    def _stopper(self, wake_read: int) -> None:
        """On the first stop signal: set the flags the claim loop and the job check; if the
        loop has not ended stop_grace_s later, give the job back and exit."""
        signum = os.read(wake_read, 1)[0]
        log.info("worker %s: signal %s, stopping", self.id, signum)
        self.stopping.set()
        ctx = self.current
        if ctx is not None:
            ctx.stop.set()
        if not self.done.wait(self.settings.stop_grace_s):
            self._force_stop()

    def _force_stop(self) -> NoReturn:
        """The claim loop has not ended within stop_grace_s of a stop (a job in a long native
        call): end the job's attempt from this thread, then exit."""
        ctx = self.current
        if ctx is not None:
            grace = self.settings.stop_grace_s
            log.warning("job %s reached no safe point %.0f s after the stop", ctx.job.id, grace)
            ctx.lost.set()  # should the main thread reach a safe point, it writes nothing
            self._end_attempt_once(ctx)
        self._exit_now()

    def _end_attempt_once(self, ctx: JobContext) -> None:
        """Cancelled if asked, else back to the queue (no crash counted); one try: if the
        database is busy past busy_timeout, the lease runs out and the reaper re-queues it."""
        try:
            if ctx.cancel.is_set():
                error = "cancelled by request (forced stop)"
                jobqueue.finish(self.db, ctx.lease, JobStatus.cancelled, error=error)
            else:
                jobqueue.release(self.db, ctx.lease, f"worker {self.id} stopping (forced)")
            log.info("job %s: %s", ctx.job.id, "cancelled" if ctx.cancel.is_set() else "given back")
        except jobqueue.LeaseLost:
            pass  # it ended meanwhile
        except Exception as e:
            log.warning("job %s: not given back (%s); its lease will expire", ctx.job.id, e)

    def _exit_now(self) -> NoReturn:
        """Exit from a thread other than the main one, which is stuck in the job: the job's
        child processes (rollouts, live view) killed, no interpreter finalisation (it would
        wait for the main thread)."""
        for child in multiprocessing.active_children():
            with contextlib.suppress(Exception):
                child.kill()
        self._seen(WorkerState.stopped)
        log.info("worker %s: exiting", self.id)
        with contextlib.suppress(Exception):
            sys.stderr.flush()
            sys.stdout.flush()
        os._exit(0)


# --- command line -----------------------------------------------------------------------

FLAGS: dict[str, str] = {}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rolah worker", description="Claim and run queued jobs, one at a time."
    )
    fields = ["data_dir", "database_url", "lease_s", "poll_interval_s", "cancel_grace_s"]
    fields.append("stop_grace_s")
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
    install_test_pause()
    runner = Runner(settings, args.worker_id)
    runner.install_signal_handlers()
    return runner.run(once=args.once, max_jobs=args.max_jobs)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
