"""A short fault campaign (benchmarks/fault_campaign.py; the long one's figures are in
docs/promises.md): real `rolah worker` processes stopped by SIGTERM and SIGKILL at the
moments that break a job when a stop is thrown into it (an import, a checkpoint or plot
write, the finish) and at random ones, on the suite's database backend. No job may fail
or get lost, none may run again after it succeeded or redo work past a checkpoint, the
study must succeed, a SIGTERM never counts a crash and every stopped worker exits cleanly.
"""

from __future__ import annotations

import pytest

from benchmarks.fault_campaign import run_backend

MOMENTS = ("import torch", "checkpoint write", "plot write", "results write", "finish", "random")


@pytest.mark.slow  # about two minutes; CI runs it (-m "slow or not slow")
@pytest.mark.promise(1, 2, 5)
def test_stops_at_any_moment_fail_no_job_and_lose_none(request, database_url, figures):
    backend = request.config.getoption("--backend")
    only = {"moments": MOMENTS, "signals": ("SIGTERM", "SIGKILL")}
    f = run_backend(backend, trials=8, seed=1, only=only, database_url=database_url)
    assert f["trials"] == 8 and set(f["stops"]) == {"SIGTERM", "SIGKILL"}, f["stops"]
    assert f["moments_reached"] >= 4, f["moments"]  # the hook placed most stops exactly
    assert f["jobs_failed"] == {} and f["jobs_lost"] == [], f
    assert f["jobs_run_after_success"] == [] and f["iterations_redone_past_a_checkpoint"] == []
    assert f["studies"] >= 1 and f["studies_failed"] == []
    assert f["crashes_counted_for_a_sigterm"] == [] and f["fatal_errors"] == 0
    assert set(f["sigterm_exit_codes"]) == {"0"}, f["sigterm_exit_codes"]
    assert f["jobs_succeeded"] == f["jobs"] - f["jobs_cancelled"]
    for name in ("trials", "moments_reached", "jobs", "jobs_succeeded"):
        figures.record(name, f[name])
