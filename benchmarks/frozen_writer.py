"""How often a worker frozen at a random moment holds SQLite's write lock.

A real `rolah serve` with 2 workers trains a tiny job; the probe SIGSTOPs the training
worker `--stops` times at random moments and, while it is stopped, tries `BEGIN IMMEDIATE`
from another connection with a 1 s timeout. A stop that lands inside one of the worker's
write transactions keeps the lock: nobody else can write until SIGCONT (SQLite cannot
break a live process's lock). It prints the fraction; the fencing test
(tests/acceptance/test_service.py) stops its worker outside a write for this reason.

    .venv/bin/python benchmarks/frozen_writer.py --stops 200
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.helpers.api import TINY_TRAIN
from tests.helpers.service import (
    get_job,
    start_service,
    stop_service,
    submit_train,
    wait_for,
)


def probe(pid: int, db_path: Path, stops: int, rng: random.Random) -> int:
    """SIGSTOP `pid` `stops` times; the count of stops that found the write lock held."""
    held = 0
    conn = sqlite3.connect(db_path, timeout=1.0, isolation_level=None)
    for _ in range(stops):
        time.sleep(rng.uniform(0.05, 0.3))
        os.kill(pid, signal.SIGSTOP)
        try:
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("ROLLBACK")
        except sqlite3.OperationalError:
            held += 1
        finally:
            os.kill(pid, signal.SIGCONT)
    conn.close()
    return held


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stops", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        service = start_service(base / "data", base / "serve.log")
        try:
            with service.client() as c:
                spec = {**TINY_TRAIN, "iterations": 1000, "checkpoint_interval": 2}
                job_id = submit_train(c, spec)["id"]
                metrics = f"/api/v1/jobs/{job_id}/metrics"
                wait_for(lambda: c.get(metrics).json()["items"], 120, "a metric")
                worker_id = get_job(c, job_id)["worker_id"]
                (worker,) = [w for w in service.workers(c) if w["id"] == worker_id]
                started = time.monotonic()
                held = probe(
                    worker["pid"], base / "data" / "rolah.db", args.stops, random.Random(args.seed)
                )
                seconds = time.monotonic() - started
        finally:
            stop_service(service)
    print(f"stops: {args.stops} in {seconds:.0f} s")
    print(f"write lock held at the stop: {held} ({100 * held / args.stops:.1f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
