"""`rolah serve`: the API (uvicorn) and N worker processes, stopped together.

The parent process migrates the database (alembic kept quiet), creates the
token file if there is none, binds the port, starts `rolah worker` children,
runs uvicorn with the lease reaper in its lifespan, restarts a worker that
dies, and on SIGINT/SIGTERM stops uvicorn, sends SIGTERM to every worker,
waits `--grace` seconds, then SIGKILLs the rest. Once it listens it prints a
short summary (URL, token file, workers); at `--log-level INFO` uvicorn's own
start-up lines are left out, and every log line has its tokens redacted
(server/logs.py).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING

from server.logs import install_redaction, quiet
from server.settings import (
    SETTING_FLAGS,
    TOKEN_FILE,
    Settings,
    add_setting_flags,
    ensure_token,
    parse_command,
)
from worker.rl.cores import usable_cores

if TYPE_CHECKING:
    import uvicorn

log = logging.getLogger("rolah.serve")

FLAGS: dict[str, str] = {}


def default_workers() -> int:
    return max(1, (os.cpu_count() or 2) // 2)


def cores_per_worker(settings: Settings, workers: int) -> int:
    """Each worker's share of the machine: --worker-cores, else the cores / workers."""
    return settings.worker_cores or max(1, usable_cores() // max(1, workers))


def worker_settings(settings: Settings, grace: float) -> Settings:
    """The workers' settings: stop_grace_s at most half of --grace, so that a worker whose job
    does not stop in time gives the job back itself, before the SIGKILL (no crash counted)."""
    return settings.model_copy(update={"stop_grace_s": min(settings.stop_grace_s, grace / 2)})


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rolah serve", description="Run the API and worker processes.")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: cores/2); the cores are divided among them, so each "
        "job's rollout processes and updates use cores / workers (--worker-cores sets it)",
    )
    FLAGS.update(add_setting_flags(p, list(SETTING_FLAGS)))
    p.add_argument("--grace", type=float, default=10.0, help="seconds workers get to stop")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


class Supervisor:
    """The worker children: start, restart when one dies, stop (TERM, wait, KILL)."""

    def __init__(self, settings: Settings, count: int, log_level: str) -> None:
        self.settings, self.count, self.log_level = settings, count, log_level
        self.children: list[subprocess.Popen[bytes]] = []
        self.stopping = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        for name, value in self.settings.model_dump(exclude_none=True).items():
            if isinstance(value, str | int | float) or hasattr(value, "__fspath__"):
                env[f"ROLAH_{name.upper()}"] = str(value)
        env["ROLAH_DATA_DIR"] = str(self.settings.data_dir.resolve())
        env["ROLAH_DATABASE_URL"] = self.settings.resolved_database_url
        env["ROLAH_PARENT_PID"] = str(os.getpid())
        env["ROLAH_WORKER_CORES"] = str(cores_per_worker(self.settings, self.count))
        env.setdefault("OMP_NUM_THREADS", "1")  # workers share the cores: one torch thread each
        return env

    def _spawn(self) -> subprocess.Popen[bytes]:
        cmd = [sys.executable, "-m", "worker.runner", "--log-level", self.log_level]
        child = subprocess.Popen(cmd, env=self._env(), start_new_session=True)
        log.debug("started worker pid %s", child.pid)
        return child

    def start(self) -> None:
        self.children = [self._spawn() for _ in range(self.count)]
        self._thread.start()

    def _watch(self) -> None:
        while not self.stopping.wait(1.0):
            for i, child in enumerate(self.children):
                if child.poll() is not None and not self.stopping.is_set():
                    log.warning(
                        "worker pid %s exited (%s); restarting", child.pid, child.returncode
                    )
                    self.children[i] = self._spawn()

    def stop(self, grace: float) -> None:
        self.stopping.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for child in self.children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for child in self.children:
            try:
                child.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("worker pid %s ignored SIGTERM; killing it", child.pid)
                child.kill()
                child.wait()


def url_of(settings: Settings, sock: socket.socket) -> str:
    """The address to open: the bound port; a wildcard bind shown as 127.0.0.1."""
    host = settings.host if settings.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{sock.getsockname()[1]}/"


def summary(settings: Settings, url: str, supervisor: Supervisor) -> str:
    """What a user needs once the server listens, and nothing else."""
    if settings.token:
        token = "ROLAH_TOKEN (from the environment)"
    else:
        token = str(settings.data_dir.resolve() / TOKEN_FILE)
    pids = ", ".join(str(c.pid) for c in supervisor.children)
    workers = f"{supervisor.count} (pid {pids})" if pids else "none (--workers 0)"
    return (
        f"rolah serve is up at {url}\n"
        f"  dashboard  {url}  (paste the token once)\n"
        f"  API        {url}api/v1  (Authorization: Bearer TOKEN; docs at {url}docs)\n"
        f"  token      {token}\n"
        f"  workers    {workers}\n"
        f"  data       {settings.data_dir.resolve()}"
    )


def listening_server(config: uvicorn.Config, on_started: Callable[[], None]) -> uvicorn.Server:
    """uvicorn's Server, calling `on_started` once it listens (after the app's startup)."""
    import uvicorn

    class Server(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            if self.started:
                on_started()

    return Server(config)


def run(settings: Settings, workers: int, grace: float, log_level: str) -> int:
    import uvicorn

    from server.app import create_app
    from server.db import Database, upgrade

    db = Database(settings.resolved_database_url, settings.busy_timeout_ms)
    with quiet("alembic"):
        upgrade(db)
    db.dispose()
    token = ensure_token(settings)
    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=log_level.lower()
    )
    install_redaction(token)  # after uvicorn.Config, which replaces uvicorn's handlers
    if log_level == "INFO":  # its start and stop lines; the summary below says what matters
        logging.getLogger("uvicorn.error").setLevel(logging.WARNING)
    sock = config.bind_socket()  # before the workers start: a port in use stops here
    url = url_of(settings, sock)
    supervisor = Supervisor(worker_settings(settings, grace), workers, log_level)
    supervisor.start()
    signals: list[int] = []

    def remember(signum: int, _frame: FrameType | None) -> None:
        signals.append(signum)  # uvicorn re-raises the signal it handled after it stops

    def announce() -> None:
        log.info("%s", summary(settings, url, supervisor))

    previous = {s: signal.signal(s, remember) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        listening_server(config, announce).run(sockets=[sock])
    finally:
        sock.close()
        supervisor.stop(grace)
        for s, handler in previous.items():
            signal.signal(s, handler)
    log.info("stopped")
    return 0


def main(argv: list[str]) -> int:
    p = parser()
    parsed = parse_command(p, argv, FLAGS)
    if isinstance(parsed, int):
        return parsed
    args, settings = parsed
    workers = default_workers() if args.workers is None else args.workers
    if not 0 <= workers <= 256:
        print(f"{p.prog}: error: --workers: must be between 0 and 256", file=sys.stderr)
        return 2
    if args.grace < 0:
        print(f"{p.prog}: error: --grace: must be at least 0", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s [serve %(process)d] %(message)s"
    )
    return run(settings, workers, args.grace, args.log_level)
