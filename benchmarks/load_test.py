"""Load test of the job service: API clients and queue workers at once (docs/promises.md, 8).

A real `rolah serve` API process (uvicorn, SQLite WAL) takes submissions and polls from
`--clients` HTTP clients while `--workers` worker processes claim jobs, heartbeat them,
record metric rows and finish them through the same queue code the real workers run (no
training: the point is the database). It runs for `--duration` seconds and reports, per
operation, the count, throughput and p50/p99 latency, every HTTP status seen, the 5xx
count and every "database is locked" error (a worker's OperationalError, or one in the
API's log). Not a test: it prints figures; `--json FILE` also stores them (the promise
table reads docs/promises/load.json). `tests/acceptance/test_load.py` runs a short one.

    .venv/bin/python benchmarks/load_test.py --duration 180 --clients 8 --workers 4 \\
        --json docs/promises/load.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_api import percentile, start_api
from tests.helpers.configs import TINY_TRAIN

HEARTBEATS_PER_JOB = 3
METRICS_PER_JOB = 2


class Tally:
    """Latencies per operation and HTTP statuses, shared by the client threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = {}
        self.status: Counter[str] = Counter()
        self.failures: list[str] = []

    def add(self, op: str, r: httpx.Response | None, dt: float) -> None:
        with self.lock:
            if r is None:
                self.status["transport error"] += 1
                self.failures.append(f"{op}: no response")
                return
            self.status[str(r.status_code)] += 1
            if r.status_code >= 500:
                self.failures.append(f"{op}: {r.status_code} {r.text[:200]}")
            self.latency.setdefault(op, []).append(dt)


def _timed(tally: Tally, op: str, call: Any, *args: Any, **kw: Any) -> httpx.Response | None:
    t0 = time.perf_counter()
    try:
        r = call(*args, **kw)
    except httpx.HTTPError:
        r = None
    tally.add(op, r, time.perf_counter() - t0)
    return r


def client_loop(base: str, token: str, until: float, tally: Tally) -> None:
    """Submit, then poll the job, the job list and its metrics, until the deadline."""
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=60) as c:
        while time.monotonic() < until:
            body = {"kind": "train", "config": TINY_TRAIN}
            r = _timed(tally, "submit", c.post, "/api/v1/jobs", json=body)
            if r is None or r.status_code != 201:
                continue
            job = r.json()["id"]
            _timed(tally, "status", c.get, f"/api/v1/jobs/{job}")
            _timed(tally, "list", c.get, "/api/v1/jobs", params={"limit": 20})
            _timed(tally, "metrics", c.get, f"/api/v1/jobs/{job}/metrics")


def worker_loop(url: str, name: str, until: float, out: mp.Queue) -> None:  # type: ignore[type-arg]
    """Claim, heartbeat, record metrics, finish: the writes a real worker makes, no training."""
    from sqlalchemy.exc import OperationalError

    from server import jobqueue
    from server.db import Database
    from server.models import JobStatus

    db = Database(url)
    ops: Counter[str] = Counter()
    locked: list[str] = []
    while time.monotonic() < until:
        try:
            claimed = jobqueue.claim(db, name, 30.0)
            ops["claim"] += 1
            if claimed is None:
                time.sleep(0.05)
                continue
            lease = claimed[0]
            for i in range(max(HEARTBEATS_PER_JOB, METRICS_PER_JOB)):
                if i < HEARTBEATS_PER_JOB:
                    jobqueue.heartbeat(db, lease, 30.0)
                    ops["heartbeat"] += 1
                if i < METRICS_PER_JOB:
                    jobqueue.record_metric(db, lease, i + 1, {"iteration": i + 1})
                    ops["metric"] += 1
            jobqueue.finish(db, lease, JobStatus.succeeded, result={"load": True})
            ops["finish"] += 1
        except OperationalError as e:
            locked.append(str(e)[:200])
    db.dispose()
    out.put((dict(ops), locked))


def run_load(
    duration: float, clients: int, workers: int, database_url: str | None = None
) -> dict[str, Any]:
    """One load run; returns its figures. database_url: default a SQLite file in a temp dir."""
    with tempfile.TemporaryDirectory() as tmp:
        data, log = Path(tmp) / "data", Path(tmp) / "api.log"
        proc, base = start_api(data, log, database_url)
        try:
            token = (data / "token").read_text().strip()
            url = database_url or f"sqlite:///{(data / 'rolah.db').resolve()}"
            until = time.monotonic() + duration
            ctx = mp.get_context("spawn")
            out = ctx.Queue()
            procs = [
                ctx.Process(target=worker_loop, args=(url, f"load-{i}", until, out))
                for i in range(workers)
            ]
            for p in procs:
                p.start()
            tally = Tally()
            threads = [
                threading.Thread(target=client_loop, args=(base, token, until, tally))
                for _ in range(clients)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            results = [out.get(timeout=120) for _ in procs]
            for p in procs:
                p.join(timeout=30)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        api_log = log.read_text(errors="replace")
    f = figures(duration, clients, workers, tally, results, api_log)
    return f | {"database": "PostgreSQL" if database_url else "SQLite WAL"}


def figures(
    duration: float,
    clients: int,
    workers: int,
    tally: Tally,
    results: list[tuple[dict[str, int], list[str]]],
    api_log: str,
) -> dict[str, Any]:
    worker_ops: Counter[str] = Counter()
    for ops, _ in results:
        worker_ops.update(ops)
    worker_locked = [e for _, errs in results for e in errs]
    http = {
        op: {
            "n": len(xs),
            "per_s": len(xs) / duration,
            "p50_ms": 1e3 * statistics.median(xs),
            "p99_ms": 1e3 * percentile(xs, 0.99),
        }
        for op, xs in sorted(tally.latency.items())
    }
    return {
        "format": "rolah-load-test",
        "measured_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "duration_s": duration,
        "clients": clients,
        "workers": workers,
        "http": http,
        "http_status": dict(sorted(tally.status.items())),
        "http_5xx": sum(n for code, n in tally.status.items() if code.startswith("5")),
        "http_failures": tally.failures[:10],
        "worker_ops": dict(worker_ops),
        "worker_ops_per_s": sum(worker_ops.values()) / duration,
        "jobs_finished": worker_ops["finish"],
        "database_locked_errors": len(worker_locked) + api_log.lower().count("database is locked"),
        "worker_errors": worker_locked[:10],
        "cpu_count": os.cpu_count(),
    }


def print_figures(f: dict[str, Any]) -> None:
    print(
        f"load test: {f['duration_s']:.0f} s, {f['clients']} API clients, "
        f"{f['workers']} queue worker processes, one uvicorn process, "
        f"{f.get('database', 'SQLite WAL')}"
    )
    for op, h in f["http"].items():
        print(
            f"  {op:<8} n={h['n']:>7}  {h['per_s']:6.1f}/s  p50={h['p50_ms']:7.1f} ms"
            f"  p99={h['p99_ms']:7.1f} ms"
        )
    ops = f["worker_ops"]
    rate, done = f["worker_ops_per_s"], f["jobs_finished"]
    print(f"  workers: {ops} = {rate:.0f} writes/s, {done} jobs done")
    print(f"  HTTP statuses {f['http_status']}; 5xx: {f['http_5xx']}")
    print(f"  'database is locked' errors: {f['database_locked_errors']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--duration", type=float, default=180.0, help="seconds of load (5..3600)")
    p.add_argument("--clients", type=int, default=8, choices=range(1, 65), metavar="1..64")
    p.add_argument("--workers", type=int, default=4, choices=range(1, 33), metavar="1..32")
    p.add_argument("--json", default=None, help="also write the figures here")
    p.add_argument(
        "--database-url", default=None, help="an empty database (default: SQLite in a temp dir)"
    )
    args = p.parse_args(argv)
    if not 5 <= args.duration <= 3600:
        p.error("--duration: between 5 and 3600 seconds")
    f = run_load(args.duration, args.clients, args.workers, args.database_url)
    print_figures(f)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(f, indent=1) + "\n")
    return 1 if f["http_5xx"] or f["database_locked_errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
