"""SQLite settings: WAL, busy_timeout, foreign keys, BEGIN IMMEDIATE for writes."""

from __future__ import annotations

import sqlite3

import pytest
from sqlalchemy import text

from server.db import Database

pytestmark = pytest.mark.sqlite_only  # PostgreSQL's counterparts: test_postgres.py


@pytest.fixture
def sqlite_db(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'x.db'}", busy_timeout_ms=1234)
    yield db, tmp_path / "x.db"
    db.dispose()


@pytest.mark.promise(8)
def test_pragmas(sqlite_db):
    db, _ = sqlite_db
    with db.read() as s:
        assert s.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert s.execute(text("PRAGMA busy_timeout")).scalar() == 1234
        assert s.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert s.execute(text("PRAGMA synchronous")).scalar() == 1  # NORMAL


def _try_write(path) -> bool:
    other = sqlite3.connect(path, timeout=0, isolation_level=None)
    try:
        other.execute("BEGIN IMMEDIATE")
        other.execute("ROLLBACK")
        return True
    except sqlite3.OperationalError as e:
        assert "locked" in str(e)
        return False
    finally:
        other.close()


@pytest.mark.promise(8)
def test_write_session_takes_the_write_lock_at_begin(sqlite_db):
    db, path = sqlite_db
    with db.write() as s:
        s.execute(text("SELECT 1"))  # a read only: a deferred BEGIN would not lock yet
        assert not _try_write(path)
    assert _try_write(path)


@pytest.mark.promise(8)
def test_read_session_does_not_block_writers(sqlite_db):
    db, path = sqlite_db
    with db.read() as s:
        s.execute(text("SELECT 1"))
        assert _try_write(path)
