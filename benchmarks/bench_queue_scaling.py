"""Queue scaling on PostgreSQL: many short jobs drained by 1, 2 and 4 worker processes.

A throwaway PostgreSQL server on loopback (tests/helpers/postgres.py: initdb, pg_ctl) and a
fresh migrated database per run. Each run queues `--jobs` jobs, then W worker processes
drain them through the queue code the real workers run (server/jobqueue.py: claim with FOR
UPDATE SKIP LOCKED, 3 heartbeats, 2 metric rows, finish; no training: the point is the
database). A monitor samples pg_locks every 5 ms for lock waits (a backend waiting on a
lock another holds). Reported per W: jobs/s, claim latency p50/p99 (claims that got a
job), empty claims, lock-wait samples, and the ratio of jobs/s to W = 1's, all measured
in one run, and the same drains on an SQLite file (WAL) as the single-machine baseline.
Not a test: it prints figures; `--json FILE` stores them.

    .venv/bin/python benchmarks/bench_queue_scaling.py --jobs 400 --workers 1 2 4
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_api import percentile
from tests.helpers import postgres

HEARTBEATS, METRICS = 3, 2


def drain(url: str, name: str, out: Any) -> None:
    """Claim until the queue is empty; the latency of every claim that got a job."""
    from server import jobqueue
    from server.db import Database
    from server.models import JobStatus

    db = Database(url)
    latencies: list[float] = []
    empty = 0
    while True:
        t0 = time.perf_counter()
        claimed = jobqueue.claim(db, name, 60.0)
        dt = time.perf_counter() - t0
        if claimed is None:
            empty += 1
            if empty >= 3:  # three empty claims in a row: the queue is drained
                break
            time.sleep(0.01)
            continue
        empty = 0
        latencies.append(dt)
        lease = claimed[0]
        for _ in range(HEARTBEATS):
            jobqueue.heartbeat(db, lease, 60.0)
        for i in range(METRICS):
            jobqueue.record_metric(db, lease, i + 1, {"iteration": i + 1})
        jobqueue.finish(db, lease, JobStatus.succeeded, result={"bench": True})
    db.dispose()
    out.put((name, latencies, empty))


class LockMonitor(threading.Thread):
    """Samples pg_locks: how often some backend waits on a lock (not granted)."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.samples, self.waiting = url, 0, 0
        self.stop = threading.Event()

    def run(self) -> None:
        import psycopg

        with psycopg.connect(postgres.conninfo(self.url), autocommit=True) as conn:
            while not self.stop.wait(0.005):
                row = conn.execute("SELECT count(*) FROM pg_locks WHERE NOT granted").fetchone()
                self.samples += 1
                self.waiting += int(row[0] > 0) if row else 0


def one_run(admin_url: str | None, jobs: int, workers: int, tmp: Path) -> dict[str, Any]:
    """One drain; admin_url None: an SQLite file (WAL) instead, for the baseline."""
    from server import jobqueue
    from server.db import Database, upgrade

    name = f"scaling_w{workers}_{os.getpid()}"
    if admin_url is None:
        url = f"sqlite:///{tmp / (name + '.db')}"
    else:
        url = postgres.create_database(admin_url, name)
    db = Database(url)
    upgrade(db)
    for i in range(jobs):
        jobqueue.enqueue(db, "train", {"bench": i}, total_iterations=METRICS)
    db.dispose()
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    monitor = LockMonitor(url)
    if admin_url is not None:
        monitor.start()
    procs = [ctx.Process(target=drain, args=(url, f"w{i}", out)) for i in range(workers)]
    t0 = time.perf_counter()
    for p in procs:
        p.start()
    results = [out.get(timeout=600) for _ in procs]
    elapsed = time.perf_counter() - t0
    for p in procs:
        p.join(timeout=30)
    monitor.stop.set()
    if admin_url is not None:
        monitor.join(timeout=5)
        postgres.drop_database(url)
    latencies = [x for _, lat, _ in results for x in lat]
    assert len(latencies) == jobs, f"{len(latencies)} of {jobs} jobs claimed"
    return {
        "backend": "sqlite" if admin_url is None else "postgresql",
        "workers": workers,
        "jobs": jobs,
        "elapsed_s": elapsed,
        "jobs_per_s": jobs / elapsed,
        "claim_p50_ms": 1e3 * statistics.median(latencies),
        "claim_p99_ms": 1e3 * percentile(latencies, 0.99),
        "per_worker_jobs": sorted(len(lat) for _, lat, _ in results),
        "lock_wait_samples": monitor.waiting,
        "lock_samples": monitor.samples,
        "lock_wait_fraction": monitor.waiting / max(1, monitor.samples),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--jobs", type=int, default=400, help="short jobs per run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--json", metavar="FILE", help="also write the figures there")
    p.add_argument("--no-sqlite", action="store_true", help="skip the SQLite baseline rows")
    args = p.parse_args(argv)
    if args.jobs < 1 or any(w < 1 for w in args.workers):
        p.error("--jobs and --workers: at least 1")
    server = postgres.start_server()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            backends = [server.admin_url] + ([] if args.no_sqlite else [None])
            runs = [one_run(b, args.jobs, w, Path(tmp)) for b in backends for w in args.workers]
    finally:
        postgres.stop_server(server)
    for r in runs:
        first = next(x for x in runs if x["backend"] == r["backend"])
        r["speedup_vs_first"] = r["jobs_per_s"] / first["jobs_per_s"]
    load = os.getloadavg()
    report = {"cpu_count": os.cpu_count(), "load_after": list(load), "runs": runs}
    print(f"{os.cpu_count()} cores, load after {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print("backend     workers  jobs/s  ratio  claim p50 ms  claim p99 ms  lock waits  per worker")
    for r in runs:
        waits = f"{r['lock_wait_samples']}/{r['lock_samples']}" if r["lock_samples"] else "-"
        print(
            f"{r['backend']:<10}  {r['workers']:>7}  {r['jobs_per_s']:6.1f}  "
            f"{r['speedup_vs_first']:5.2f}  {r['claim_p50_ms']:12.2f}  "
            f"{r['claim_p99_ms']:12.2f}  {waits:>10}  {r['per_worker_jobs']}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
