"""Benchmark the job service: API latency under concurrent clients, and queue claim throughput.

Not a test: prints figures. Everything runs on 127.0.0.1 in a temp data dir
and is bounded in clients, time and jobs.

Usage:
    .venv/bin/python benchmarks/bench_api.py [--clients 8] [--duration 10]
        [--claim-procs 4] [--claim-jobs 2000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.helpers.configs import TINY_TRAIN  # the tests' tiny run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def start_api(
    data_dir: Path, log: Path | None = None, database_url: str | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """`rolah serve --workers 0` on a free 127.0.0.1 port; stderr to `log` (or dropped).
    database_url: ROLAH_DATABASE_URL (default the data dir's SQLite file)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env["ROLAH_DATA_DIR"] = str(data_dir)
    env |= {"ROLAH_DATABASE_URL": database_url} if database_url else {}
    cmd = [
        sys.executable,
        "-m",
        "worker.cli",
        "serve",
        "--workers",
        "0",
        "--port",
        str(port),
        "--max-queued",
        "1000000",
        "--log-level",
        "WARNING",
    ]
    stderr = log.open("wb") if log is not None else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, env=env, stderr=stderr, stdout=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("the API did not start")


def _client_loop(
    base: str, token: str, until: float, submit: list[float], status: list[float], errors: list[str]
) -> None:
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}) as c:
        while time.monotonic() < until:
            t0 = time.perf_counter()
            r = c.post("/api/v1/jobs", json={"kind": "train", "config": TINY_TRAIN})
            t1 = time.perf_counter()
            if r.status_code != 201:
                errors.append(f"submit {r.status_code}")
                continue
            s = c.get(f"/api/v1/jobs/{r.json()['id']}")
            t2 = time.perf_counter()
            if s.status_code != 200:
                errors.append(f"status {s.status_code}")
            submit.append(t1 - t0)
            status.append(t2 - t1)


def bench_api(clients: int, duration: float) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        proc, base = start_api(Path(tmp) / "data")
        try:
            token = (Path(tmp) / "data" / "token").read_text().strip()
            submit: list[float] = []
            status: list[float] = []
            errors: list[str] = []
            until = time.monotonic() + duration
            args = (base, token, until, submit, status, errors)
            threads = [threading.Thread(target=_client_loop, args=args) for _ in range(clients)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
    print(f"API, {clients} concurrent clients, {duration:.0f} s, one uvicorn process:")
    for name, xs in (("submit (POST /jobs)", submit), ("status (GET /jobs/{id})", status)):
        if xs:
            print(
                f"  {name:<24} n={len(xs):>6}  p50={1e3 * statistics.median(xs):7.1f} ms"
                f"  p99={1e3 * percentile(xs, 0.99):7.1f} ms  ({len(xs) / duration:.0f}/s)"
            )
    print(f"  errors: {len(errors)} {sorted(set(errors))[:5]}")


def _claimer(url: str, worker: str, out: mp.Queue) -> None:  # type: ignore[type-arg]
    from sqlalchemy.exc import OperationalError

    from server import jobqueue
    from server.db import Database
    from server.models import JobStatus

    db = Database(url)
    done = locked = 0
    while True:
        try:
            claimed = jobqueue.claim(db, worker, 30.0)
            if claimed is None:
                break
            jobqueue.finish(db, claimed[0], JobStatus.succeeded)
            done += 1
        except OperationalError:
            locked += 1
    out.put((done, locked))


def bench_claims(procs: int, jobs: int) -> None:
    from server import jobqueue
    from server.db import Database, upgrade

    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        db = Database(url)
        upgrade(db)
        for i in range(jobs):
            jobqueue.enqueue(db, "train", {"i": i})
        db.dispose()
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        workers = [ctx.Process(target=_claimer, args=(url, f"w{i}", out)) for i in range(procs)]
        t0 = time.perf_counter()
        for w in workers:
            w.start()
        results = [out.get(timeout=600) for _ in workers]
        elapsed = time.perf_counter() - t0
        for w in workers:
            w.join()
    done = sum(r[0] for r in results)
    locked = sum(r[1] for r in results)
    print(f"Queue, {procs} processes claiming and finishing {jobs} jobs (SQLite WAL):")
    print(f"  {done} claim+finish in {elapsed:.2f} s: {done / elapsed:.0f} jobs/s")
    print(f"  'database is locked' errors: {locked}; per process: {[r[0] for r in results]}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--clients", type=int, default=8, choices=range(1, 65), metavar="1..64")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of load (at most 60)")
    p.add_argument("--claim-procs", type=int, default=4, choices=range(1, 33), metavar="1..32")
    p.add_argument("--claim-jobs", type=int, default=2000, choices=range(1, 100_001), metavar="N")
    args = p.parse_args(argv)
    bench_api(args.clients, min(max(args.duration, 1.0), 60.0))
    bench_claims(args.claim_procs, args.claim_jobs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
