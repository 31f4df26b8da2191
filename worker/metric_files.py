"""A train job's metrics as files: DATA_DIR/jobs/<id>/metrics/{metrics.csv, events.out.tfevents.*}.

The worker writes each iteration there after its metric row is committed
(worker/jobs.py run_train, through worker/rl/metrics_sinks.py), so
`tensorboard --logdir DATA_DIR/jobs` shows every job as a run named
`<id>/metrics`, live. At the end of a job the files are registered as its
artifacts (downloadable from the API); a re-claimed job resumes them from its
checkpoint's iteration, as `rolah train --resume` does.
"""

from __future__ import annotations

import logging
from pathlib import Path

from worker.context import DiskFull, JobContext, register_artifacts
from worker.rl.metrics_sinks import CSV_NAME, MetricsSinks

log = logging.getLogger("rolah.worker")


def metrics_dir(ctx: JobContext) -> Path:
    return ctx.job_dir("metrics")


def job_sinks(ctx: JobContext, start: int) -> MetricsSinks:
    """The job's CSV and event file, trimmed to `start` (the iteration it resumes from)."""
    folder = metrics_dir(ctx)
    return MetricsSinks(folder / CSV_NAME, folder, start=start)


def register_metric_files(ctx: JobContext) -> int:
    """The CSV and event files as artifacts; past the quota they are dropped, with a warning
    (the training itself is done and checkpointed: the job stays a success)."""
    try:
        return register_artifacts(ctx, metrics_dir(ctx))
    except DiskFull as e:
        log.warning("job %s: metric files dropped: %s", ctx.job.id, e)
        return 0
