"""A short run of benchmarks/load_test.py: API clients and queue worker processes at once.

The benchmark itself runs for minutes (docs/promises.md); this keeps the same load for
20 s so the suite can fail on a single lock error or 5xx.
"""

from __future__ import annotations

import pytest

from benchmarks.load_test import run_load


@pytest.mark.promise(8)
def test_clients_and_workers_together_see_no_lock_error_and_no_5xx(figures):
    f = run_load(duration=20.0, clients=6, workers=3)
    assert f["http_5xx"] == 0, f["http_failures"]
    assert f["database_locked_errors"] == 0, f["worker_errors"]
    assert f["http_status"].get("201", 0) > 0 and f["jobs_finished"] > 0
    ops = f["worker_ops"]
    assert ops["heartbeat"] >= 3 * ops["finish"] and ops["metric"] >= 2 * ops["finish"]
    assert set(f["http"]) == {"submit", "status", "list", "metrics"}
    for name in ("duration_s", "clients", "workers", "jobs_finished", "http_5xx"):
        figures.record(name, f[name])
    figures.record("database_locked_errors", f["database_locked_errors"])
    figures.record("requests", sum(h["n"] for h in f["http"].values()))
    figures.record("submit_p99_ms", round(f["http"]["submit"]["p99_ms"], 1))
