"""A throwaway PostgreSQL server for the tests, and fresh databases on it.

`start_server()` runs Debian's `initdb` and `pg_ctl` (as the `postgres` user when we are
root: both refuse to run as root) on a cluster in a new temp folder, listening on a free
port of 127.0.0.1 only (no Unix socket), trust auth for the `rolah` role. `stop_server`
stops it by `pg_ctl stop` and the PID in its `postmaster.pid`, then removes the folder.

`use(admin_url)` makes that server the test session's backend (tests/conftest.py does,
under `--backend postgresql`); then `fresh_database(label)` creates a database with a
unique name and returns its SQLAlchemy URL, and `drop_database` drops it.

    python -m tests.helpers.postgres start DIR   # prints the admin URL (scripts/test.sh)
    python -m tests.helpers.postgres stop DIR
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import psycopg
from sqlalchemy import make_url

ROLE = "rolah"
BIN_ENV = "ROLAH_PG_BIN"
"""Folder of initdb and pg_ctl; default: the newest /usr/lib/postgresql/*/bin."""
SETTINGS = {
    "listen_addresses": "'127.0.0.1'",
    "unix_socket_directories": "''",
    "max_connections": "300",
    "shared_buffers": "'32MB'",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pg_bin() -> Path:
    if os.environ.get(BIN_ENV):
        return Path(os.environ[BIN_ENV])
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"), key=lambda p: int(p.parts[-3]))
    if found:
        return found[-1].parent
    initdb = shutil.which("initdb")
    if initdb is None:
        raise RuntimeError("no PostgreSQL server binaries: apt-get install postgresql")
    return Path(initdb).parent


def _as_owner(cmd: list[str]) -> list[str]:
    """initdb and pg_ctl refuse root: run them as `postgres` (or `nobody`) when we are root."""
    if os.geteuid() != 0:
        return cmd
    return ["runuser", "-u", _owner(), "--", *cmd]


def _owner() -> str:
    import pwd

    try:
        pwd.getpwnam("postgres")
        return "postgres"
    except KeyError:
        return "nobody"


@dataclass
class PgServer:
    """One cluster in `base` (data in base/data, log in base/server.log)."""

    base: Path
    port: int

    @property
    def data(self) -> Path:
        return self.base / "data"

    @property
    def admin_url(self) -> str:
        return f"postgresql+psycopg://{ROLE}@127.0.0.1:{self.port}/postgres"

    def pid(self) -> int | None:
        try:
            return int((self.data / "postmaster.pid").read_text().split()[0])
        except (FileNotFoundError, IndexError, ValueError):
            return None

    def ctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        log = self.base / "server.log"
        cmd = _as_owner([str(pg_bin() / "pg_ctl"), "-D", str(self.data), "-l", str(log), *args])
        return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=120)

    def restart(self) -> None:
        """`pg_ctl restart -m fast`: every session is cut, the server comes back on its port."""
        self.ctl("restart", "-m", "fast", "-w", "-t", "60")

    def log(self) -> str:
        path = self.base / "server.log"
        return path.read_text(errors="replace") if path.exists() else ""


def start_server(base: Path | None = None) -> PgServer:
    """initdb a cluster in `base` (default: a new folder in /tmp) and start it, 127.0.0.1 only."""
    base = Path(tempfile.mkdtemp(prefix="rolah-pg-")) if base is None else base
    base.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:
        shutil.chown(base, _owner(), _owner())
    initdb = [str(pg_bin() / "initdb"), "-D", str(base / "data"), "-U", ROLE, "-A", "trust"]
    initdb += ["-E", "UTF8", "--no-sync"]
    subprocess.run(_as_owner(initdb), capture_output=True, check=True, timeout=120)
    server = PgServer(base, free_port())
    conf = {**SETTINGS, "port": str(server.port)}
    with open(server.data / "postgresql.conf", "a") as f:
        f.writelines(f"{k} = {v}\n" for k, v in conf.items())
    (base / "port").write_text(f"{server.port}\n")
    server.ctl("start", "-w", "-t", "60")
    return server


def server_in(base: Path) -> PgServer:
    """The server `start_server(base)` made (its port is in base/port)."""
    return PgServer(base, int((base / "port").read_text()))


def stop_server(server: PgServer, remove: bool = True) -> None:
    """pg_ctl stop -m fast; if it is still up after that, SIGKILL the postmaster by its PID."""
    pid = server.pid()
    if pid is not None:
        stopped = server.ctl("stop", "-m", "fast", "-w", "-t", "30", check=False)
        if stopped.returncode != 0:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            time.sleep(0.5)
    if remove:
        shutil.rmtree(server.base, ignore_errors=True)


# --- databases on the session's server --------------------------------------------------

_ADMIN: list[str] = []  # the session's admin URL, once `use` was called
_CREATED: set[str] = set()  # databases fresh_database made and nobody dropped yet
_COUNTER = itertools.count(1)


def use(admin_url: str | None) -> None:
    """Make `admin_url` the server fresh_database creates on (None: back to SQLite)."""
    _ADMIN[:] = [admin_url] if admin_url else []


def active() -> str | None:
    """The session's admin URL, or None when the tests run on SQLite."""
    return _ADMIN[0] if _ADMIN else None


def conninfo(url: str) -> str:
    """A libpq URI for psycopg.connect from a SQLAlchemy URL, without its query (options)."""
    plain = make_url(url).set(drivername="postgresql", query={})
    return plain.render_as_string(hide_password=False)


def create_database(admin_url: str, name: str) -> str:
    """CREATE DATABASE name; returns its URL (the admin URL with the database swapped)."""
    with psycopg.connect(conninfo(admin_url), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return admin_url.rsplit("/", 1)[0] + f"/{name}"


def drop_database(url: str) -> None:
    """DROP DATABASE ... WITH (FORCE): sessions still on it (a killed worker's) are ended."""
    base, name = url.rsplit("/", 1)
    with psycopg.connect(conninfo(base + "/postgres"), autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    _CREATED.discard(url)


def drop_created() -> None:
    """Drop every database fresh_database made that is still there (end of the session)."""
    for url in sorted(_CREATED):
        drop_database(url)


def fresh_database(label: str) -> str | None:
    """A new empty database on the session's server (None on SQLite)."""
    admin = active()
    if admin is None:
        return None
    slug = re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")[:40]
    url = create_database(admin, f"t{next(_COUNTER)}_{os.getpid()}_{slug}")
    _CREATED.add(url)
    return url


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("start", "stop"):
        print("usage: python -m tests.helpers.postgres start|stop DIR", file=sys.stderr)
        return 2
    base = Path(argv[1])
    if argv[0] == "start":
        print(start_server(base).admin_url)
    elif (base / "port").exists():
        stop_server(server_in(base), remove=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
