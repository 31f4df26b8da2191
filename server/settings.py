"""Service settings, read from `ROLAH_*` environment variables (pydantic-settings)."""

from __future__ import annotations

import argparse
import os
import secrets
import sys
from pathlib import Path

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from server.db import PG_IDLE_IN_TRANSACTION_TIMEOUT_MS, PG_STATEMENT_TIMEOUT_MS, with_pg_timeouts

TOKEN_FILE = "token"


class Settings(BaseSettings):
    """Everything the API, the workers and the reaper read; one instance per process."""

    model_config = SettingsConfigDict(env_prefix="ROLAH_", extra="ignore")

    data_dir: Path = Path("./rolah-data")
    """Root of everything the service writes: database, checkpoints, artifacts, token."""
    database_url: str | None = None
    """SQLAlchemy URL; default: SQLite file `rolah.db` in the data dir."""
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = None
    """Bearer token; default: generated at first start into `<data_dir>/token`."""
    worker_cores: int = Field(default=0, ge=0, le=256)
    """CPU cores one worker's job uses: its rollout processes and its update threads.
    0: every core this process may use; `rolah serve` gives each of its workers
    cores / workers (docs/service.md, "Workers and cores")."""
    lease_s: float = Field(default=30.0, gt=0)
    """A claimed job's lease; a worker renews it every lease_s / 3."""
    reaper_interval_s: float = Field(default=5.0, gt=0)
    """How often the API process re-queues jobs whose lease expired; idle workers reap on
    the same interval, so a lost worker's job comes back with no API running."""
    max_retries: int = Field(default=3, ge=0)
    """Crash retries per job (lease expiries); one more crash ends it `failed`."""
    max_queued_jobs: int = Field(default=1000, ge=1)
    """Submissions beyond this many queued jobs get 429."""
    max_body_bytes: int = Field(default=1_000_000, ge=1024)
    """Request bodies beyond this get 413."""
    keep_checkpoints: int = Field(default=5, ge=0)
    """Checkpoints kept per job (the newest); 0 keeps all."""
    min_free_mb: int = Field(default=200, ge=0)
    """A checkpoint is not written (the job fails, saying why) with less free disk than this."""
    data_quota_mb: int = Field(default=0, ge=0)
    """Quota on the files the service registers (checkpoints + artifacts of every job);
    a checkpoint or artifact that would pass it fails its job, saying why. 0: no quota."""
    cancel_grace_s: float = Field(default=30.0, gt=0)
    """A running job that ignores its cancel flag this long is stopped by force."""
    stop_grace_s: float = Field(default=5.0, ge=0)
    """A stopped worker (SIGTERM) whose job reaches no safe point this long gives the job
    back and exits; `rolah serve` gives its workers at most half its --grace."""
    busy_timeout_ms: int = Field(default=5000, ge=0)
    """SQLite: how long a write waits for the write lock before it is a 503."""
    pg_statement_timeout_ms: int = Field(default=PG_STATEMENT_TIMEOUT_MS, ge=0)
    """PostgreSQL: a statement running (or waiting for a lock) longer is cancelled; 0: never."""
    pg_idle_in_transaction_timeout_ms: int = Field(default=PG_IDLE_IN_TRANSACTION_TIMEOUT_MS, ge=0)
    """PostgreSQL: a session idle inside a transaction this long (a frozen worker) is ended,
    its locks freed; 0: never (docs/deploy.md)."""
    cors_origins: list[str] = []
    """Browser origins allowed by CORS; none by default."""
    allowed_hosts: list[str] = ["127.0.0.1", "localhost", "::1"]
    """Host headers the API answers (`host` too, unless a wildcard); "*" allows any.

    A page on another site that rebinds its DNS name to 127.0.0.1 sends its own
    name as Host, so this refuses it (DNS rebinding; docs/promises.md, promise 12)."""
    poll_interval_s: float = Field(default=1.0, gt=0)
    """How often an idle worker polls for a job."""
    live_view: bool = True
    """Run a viser live view (127.0.0.1, free port) per training job; proxied at /jobs/ID/live/."""
    live_render_every: int = Field(default=5, ge=1, le=10_000)
    """Iterations between the live view's rendered rollouts."""
    live_steps: int = Field(default=150, ge=1, le=10_000)
    """Env steps per rendered rollout at most."""
    api_url: str | None = Field(default=None, pattern=r"^https?://[^/?#\s]+(/[^?#\s]*)?$")
    """The API's address as a worker reaches it (http://api.internal:8000). Set, the worker
    connects out to it with each job's live view (docs/live-view.md, "A worker on another
    host"): for a worker on another host than the API, whose 127.0.0.1 the API cannot reach."""

    @property
    def resolved_database_url(self) -> str:
        """database_url (a PostgreSQL one with the two timeouts in its `options`), or the
        SQLite file in the data dir."""
        if self.database_url:
            return with_pg_timeouts(
                self.database_url,
                self.pg_statement_timeout_ms,
                self.pg_idle_in_transaction_timeout_ms,
            )
        return f"sqlite:///{(self.data_dir / 'rolah.db').resolve()}"

    def ensure_data_dir(self) -> Path:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return self.data_dir.resolve()


def ensure_token(settings: Settings, announce: bool = True) -> str:
    """The bearer token: ROLAH_TOKEN, else `<data_dir>/token`, else a new one written there.

    A new token's path is printed, never the token: a server's output ends up in
    logs (docs/promises.md 12); `cat` the file to read it.
    """
    if settings.token:
        return settings.token
    path = settings.ensure_data_dir() / TOKEN_FILE
    if path.exists():
        return path.read_text().strip()
    token = secrets.token_urlsafe(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another process created it first
        return path.read_text().strip()
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    if announce:
        print(f"rolah: generated a new API token in {path} (mode 600)", file=sys.stderr)
    return token


# Settings that `rolah serve` and `rolah worker` take as flags:
# field -> (flag, type, help). Each command picks the ones it has.
SETTING_FLAGS: dict[str, tuple[str, type, str]] = {
    "host": ("--host", str, "bind address (ROLAH_HOST, default 127.0.0.1)"),
    "port": ("--port", int, "port (ROLAH_PORT, default 8000; 0 picks one)"),
    "data_dir": ("--data-dir", str, "data dir (ROLAH_DATA_DIR, default ./rolah-data)"),
    "database_url": ("--database-url", str, "database URL (ROLAH_DATABASE_URL)"),
    "lease_s": ("--lease-seconds", float, "job lease, renewed every third of it (ROLAH_LEASE_S)"),
    "reaper_interval_s": ("--reaper-interval", float, "seconds between lease reaps"),
    "max_retries": ("--max-retries", int, "crash retries per job"),
    "max_queued_jobs": ("--max-queued", int, "queued jobs before submissions get 429"),
    "poll_interval_s": ("--poll-interval", float, "idle workers' seconds between claims"),
    "cancel_grace_s": ("--cancel-grace", float, "seconds before a cancel is forced"),
    "stop_grace_s": (
        "--stop-grace",
        float,
        "seconds a stopped worker waits for its job to stop before giving it back and exiting",
    ),
    "keep_checkpoints": ("--keep-checkpoints", int, "checkpoints kept per job (0: all)"),
    "data_quota_mb": ("--data-quota-mb", int, "MB of checkpoints + artifacts in all (0: none)"),
    "api_url": (
        "--api-url",
        str,
        "the API's URL from this host, for the live view of a worker on another host "
        "(ROLAH_API_URL)",
    ),
    "worker_cores": (
        "--worker-cores",
        int,
        "cores each worker's job uses for rollouts and updates (ROLAH_WORKER_CORES; "
        "0: rolah serve divides the cores by --workers, rolah worker takes them all)",
    ),
}


def add_setting_flags(p: argparse.ArgumentParser, fields: list[str]) -> dict[str, str]:
    """Add the flags of `fields` to p; returns field -> flag for settings_from_args."""
    for name in fields:
        flag, kind, text = SETTING_FLAGS[name]
        p.add_argument(
            flag, dest=name, metavar=flag[2:].upper().replace("-", "_"), type=kind, help=text
        )
    return {name: SETTING_FLAGS[name][0] for name in fields}


def settings_from_args(args: argparse.Namespace, flags: dict[str, str]) -> Settings:
    """Settings from the environment with the flags given on top; errors name the flag."""
    overrides = {k: getattr(args, k) for k in flags if getattr(args, k, None) is not None}
    try:
        return Settings(**overrides)
    except ValidationError as e:
        err = e.errors()[0]
        name = str(err["loc"][0]) if err["loc"] else "?"
        where = flags.get(name, f"ROLAH_{name.upper()}")
        raise SystemExit(f"error: {where}: {err['msg']}") from e


def parse_command(
    p: argparse.ArgumentParser, argv: list[str], flags: dict[str, str]
) -> tuple[argparse.Namespace, Settings] | int:
    """Parse a command's flags into (args, settings), or the exit code to return."""
    try:
        args = p.parse_args(argv)
        return args, settings_from_args(args, flags)
    except SystemExit as e:
        if isinstance(e.code, str):
            print(f"{p.prog}: {e.code}", file=sys.stderr)
            return 2
        return int(e.code or 0)
