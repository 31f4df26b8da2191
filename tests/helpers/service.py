"""A real `rolah serve` (uvicorn + worker subprocesses) on a temp data dir, 127.0.0.1 only.

Its database is the data dir's SQLite file, or, when the tests run on PostgreSQL
(tests/conftest.py, --backend postgresql), a fresh database on the session's server.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from tests.helpers import postgres


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Service:
    proc: subprocess.Popen[bytes]
    port: int
    data_dir: Path
    log_path: Path
    token: str = ""
    seen_pids: set[int] = field(default_factory=set)
    database_url: str | None = None
    """ROLAH_DATABASE_URL it runs with; None: the data dir's SQLite file."""

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def url(self) -> str:
        """Its database's SQLAlchemy URL (for a test's own `Database`)."""
        return self.database_url or f"sqlite:///{(self.data_dir / 'rolah.db').resolve()}"

    def client(self) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.token}"}
        return httpx.Client(base_url=self.base, headers=headers, timeout=30)

    def workers(self, c: httpx.Client) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = c.get("/api/v1/workers").json()
        self.seen_pids.update(int(w["pid"]) for w in rows)
        return rows

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def submit_train(c: httpx.Client, config: dict[str, Any]) -> dict[str, Any]:
    """POST a training job; it must be accepted (201)."""
    r = c.post("/api/v1/jobs", json={"kind": "train", "config": config})
    assert r.status_code == 201, r.text
    job: dict[str, Any] = r.json()
    return job


def get_job(c: httpx.Client, job_id: int) -> dict[str, Any]:
    job: dict[str, Any] = c.get(f"/api/v1/jobs/{job_id}").json()
    return job


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, every: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of ours is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


FAST_LEASES = ["--lease-seconds", "3", "--reaper-interval", "1", "--grace", "15"]


def start_service(
    data_dir: Path,
    log_path: Path,
    workers: int = 2,
    flags: list[str] | None = None,
    extra_env: dict[str, str] | None = None,
    database_url: str | None = None,
) -> Service:
    """`rolah serve` as a subprocess on a free port; returns once its workers registered.

    database_url: the database to use (a restarted service passes its first one's); default
    a fresh one on the tests' PostgreSQL server, or the data dir's SQLite file."""
    port = free_port()
    database_url = database_url or postgres.fresh_database(data_dir.parent.name)
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"ROLAH_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    env |= {"ROLAH_DATABASE_URL": database_url} if database_url else {}
    env |= extra_env or {}
    cmd = [
        sys.executable,
        "-m",
        "worker.cli",
        "serve",
        "--workers",
        str(workers),
        "--port",
        str(port),
        "--poll-interval",
        "0.3",
        "--log-level",
        "INFO",
        *(FAST_LEASES if flags is None else flags),
    ]
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    service = Service(proc, port, data_dir, log_path, database_url=database_url)

    def healthy() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"rolah serve exited {proc.returncode}:\n{service.log()}")
        try:
            return httpx.get(f"{service.base}/api/v1/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(healthy, 60, "the API to answer /health")
    service.token = (data_dir / "token").read_text().strip()
    with service.client() as c:
        wait_for(lambda: len(service.workers(c)) >= workers, 60, "workers to register")
    return service


def stop_service(service: Service) -> None:
    """End what we started, by PID: the serve process, then any worker it left."""
    if service.proc.poll() is None:
        service.proc.send_signal(signal.SIGTERM)
        try:
            service.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            service.proc.kill()
            service.proc.wait()
    for pid in service.seen_pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
