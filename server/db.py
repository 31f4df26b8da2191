"""The database engine and sessions.

SQLite (the default) runs in WAL mode with a busy timeout; read transactions
start with a deferred `BEGIN`, write transactions with `BEGIN IMMEDIATE`
(docs/service.md, "What the queue guarantees"): pysqlite defers BEGIN, and a
read-then-write transaction would otherwise fail with "database is locked"
whatever the busy timeout. PostgreSQL needs none of this; its connections get a
statement timeout and an idle-in-transaction timeout (a frozen client's locks
are freed), TCP keepalives and a ping at checkout (a restarted server's dead
connections are replaced). `is_transient` names the errors worth retrying
(docs/deploy.md).
"""

from __future__ import annotations

import contextlib
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

WRITE = {"rolah_begin": "BEGIN IMMEDIATE"}
PG_STATEMENT_TIMEOUT_MS = 30_000
PG_IDLE_IN_TRANSACTION_TIMEOUT_MS = 10_000
PG_CONNECT_ARGS = {
    "connect_timeout": 10,
    "keepalives": 1,
    "keepalives_idle": 10,
    "keepalives_interval": 5,
    "keepalives_count": 3,
}
"""libpq: give up a connect after 10 s; a server gone silent is noticed in about 25 s."""
PG_TRANSIENT = {"40001", "40P01", "55P03", "57014", "57P01", "57P02", "57P03", "25P03"}
"""SQLSTATEs worth a retry: serialization failure, deadlock, lock not available, statement
cancelled (statement_timeout), server shutting down / crashed / starting up, session ended by
idle_in_transaction_session_timeout. Class 08 (connection exceptions) too."""
MIGRATION_LOCK = 7_210_001
"""pg_advisory_xact_lock key: one process at a time runs the migrations."""


def with_pg_timeouts(url: str, statement_ms: int, idle_ms: int) -> str:
    """A postgresql URL with statement_timeout and idle_in_transaction_session_timeout in its
    libpq `options`, ahead of any it has (its own `-c` comes later and wins); others as given."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "postgresql":
        return url
    ours = f"-c statement_timeout={statement_ms} -c idle_in_transaction_session_timeout={idle_ms}"
    theirs = parsed.query.get("options")
    theirs = " ".join(theirs) if isinstance(theirs, tuple) else theirs
    options = f"{ours} {theirs}" if theirs else ours
    return parsed.update_query_dict({"options": options}).render_as_string(hide_password=False)


def is_transient(exc: BaseException) -> bool:
    """A database error a retry may cure: SQLite busy or locked; on PostgreSQL a connection
    lost or refused (a restart), a statement cut by a timeout, a deadlock. Not a constraint
    violation or bad SQL."""
    if not isinstance(exc, DBAPIError):
        return False
    if exc.connection_invalidated:
        return True
    orig = exc.orig
    if type(orig).__module__.startswith("sqlite3"):
        text = str(orig).lower()
        return "locked" in text or "busy" in text
    state = getattr(orig, "sqlstate", None)
    if state is None:  # psycopg: the connection failed before the server said why
        return isinstance(exc, OperationalError)
    return state in PG_TRANSIENT or state.startswith("08")


def make_engine(url: str, busy_timeout_ms: int = 5000) -> Engine:
    """An engine for `url`; SQLite gets WAL, busy_timeout, synchronous=NORMAL, foreign keys;
    PostgreSQL the timeouts (these defaults unless the URL sets them), keepalives, pre-ping."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "postgresql":
        if parsed.drivername == "postgresql":  # SQLAlchemy's default driver is psycopg2
            parsed = parsed.set(drivername="postgresql+psycopg")
        url = parsed.render_as_string(hide_password=False)
        if "statement_timeout" not in str(parsed.query.get("options", "")):
            url = with_pg_timeouts(url, PG_STATEMENT_TIMEOUT_MS, PG_IDLE_IN_TRANSACTION_TIMEOUT_MS)
        return create_engine(url, pool_pre_ping=True, connect_args=PG_CONNECT_ARGS)
    if not url.startswith("sqlite"):
        return create_engine(url, pool_pre_ping=True)
    if url.startswith("sqlite:///") and ":memory:" not in url:
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(
        url, connect_args={"timeout": busy_timeout_ms / 1000, "check_same_thread": False}
    )
    _install_sqlite_hooks(engine, busy_timeout_ms)
    return engine


def _install_sqlite_hooks(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        _set_wal(cur, busy_timeout_ms / 1000)
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql(conn.get_execution_options().get("rolah_begin", "BEGIN"))


def _set_wal(cur: Any, timeout_s: float) -> None:
    """Switch to WAL, retrying while another connection holds the lock: the switch on a
    fresh file can answer "database is locked" without waiting in the busy handler (four
    processes migrating one new database at once saw it)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            text = str(exc).lower()
            if ("locked" not in text and "busy" not in text) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


class Database:
    """An engine plus its two kinds of session: `read()` and `write()`."""

    def __init__(self, url: str, busy_timeout_ms: int = 5000) -> None:
        self.url = url
        self.engine = make_engine(url, busy_timeout_ms)
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(self.engine.execution_options(**WRITE), expire_on_commit=False)
        # SQLite has one writer: threads of this process queue here, in order, instead of
        # polling in SQLite's busy handler (whose sleeps make the latency tail).
        self._write_lock: AbstractContextManager[Any] = (
            threading.Lock() if self.is_sqlite else contextlib.nullcontext()
        )

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self._read() as session, session.begin():
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A write transaction: BEGIN IMMEDIATE on SQLite, committed on exit."""
        with self._write_lock, self._write() as session, session.begin():
            yield session

    @property
    def is_sqlite(self) -> bool:
        return self.engine.dialect.name == "sqlite"

    def dispose(self) -> None:
        self.engine.dispose()


def upgrade(db: Database, revision: str = "head") -> None:
    """Run the alembic migrations up to `revision` (the server does this at start)."""
    from alembic import command
    from alembic.config import Config

    import migrations

    cfg = Config()
    cfg.set_main_option("script_location", next(iter(migrations.__path__)))
    with db.engine.execution_options(**WRITE).begin() as conn:
        if conn.dialect.name == "postgresql":  # SQLite's BEGIN IMMEDIATE does this
            conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK})")
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
