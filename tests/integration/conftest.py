"""Fixtures: a real database (a SQLite file in a temp dir, or a fresh PostgreSQL database under
--backend postgresql: tests/conftest.py), the app in process (tests/helpers/api.py)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.db import Database, upgrade
from server.settings import Settings
from tests.helpers.api import TEST_HOSTS, TOKEN


@pytest.fixture(autouse=True)
def allow_testclient_host(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every app a test here builds answers TestClient's Host, as ROLAH_ALLOWED_HOSTS would."""
    monkeypatch.setenv("ROLAH_ALLOWED_HOSTS", json.dumps(TEST_HOSTS))


@pytest.fixture
def settings(tmp_path: Path, database_url: str | None) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        database_url=database_url,
        token=TOKEN,
        allowed_hosts=TEST_HOSTS,
        lease_s=3.0,
        reaper_interval_s=1.0,
        max_queued_jobs=20,
        max_body_bytes=100_000,
        poll_interval_s=0.2,
        cancel_grace_s=20.0,
        worker_cores=1,  # in-process engines: a test job starts no rollout processes
    )


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database(settings.resolved_database_url, settings.busy_timeout_ms)
    upgrade(database)
    yield database
    database.dispose()


@pytest.fixture
def client(settings: Settings, db: Database) -> Iterator[TestClient]:
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as c:
        c.headers["Authorization"] = f"Bearer {TOKEN}"
        yield c
