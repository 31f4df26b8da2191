"""The migrated schema is the models' schema; the server migrates at start. On both backends
(a fresh PostgreSQL database each under --backend postgresql: tests/conftest.py)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from server.db import Database, upgrade
from server.models import Base
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
MIGRATIONS = ROOT / "migrations" / "versions"


def _url(tmp_path: Path, database_url: str | None) -> str:
    return database_url or f"sqlite:///{tmp_path / 'm.db'}"


def test_migrated_schema_matches_models(tmp_path, database_url):
    db = Database(_url(tmp_path, database_url))
    upgrade(db)
    with db.engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        diffs = compare_metadata(context, Base.metadata)
    assert diffs == []
    db.dispose()


def test_upgrade_is_idempotent_and_downgrade_empties(tmp_path, database_url):
    db = Database(_url(tmp_path, database_url))
    upgrade(db)
    upgrade(db)
    with db.engine.connect() as conn:
        head = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    assert head == sorted(p.stem[:4] for p in MIGRATIONS.glob("0*.py"))[-1]
    from alembic import command
    from alembic.config import Config

    import migrations

    cfg = Config()
    cfg.set_main_option("script_location", next(iter(migrations.__path__)))
    with db.engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "base")
    assert set(inspect(db.engine).get_table_names()) == {"alembic_version"}
    db.dispose()


def test_app_start_migrates_a_fresh_data_dir(tmp_path, database_url):
    from fastapi.testclient import TestClient

    from server.app import create_app

    settings = Settings(data_dir=tmp_path / "fresh", token="t" * 20, database_url=database_url)
    with TestClient(create_app(settings, run_reaper=False)) as c:
        assert c.get("/api/v1/health").json()["database"] == "ok"
    tables = set(inspect(Database(settings.resolved_database_url).engine).get_table_names())
    assert {"jobs", "job_events", "metrics", "checkpoints", "artifacts", "workers"} <= tables


MIGRATE_ON_CUE = """
import sys, time
from pathlib import Path
from server.db import Database, upgrade
db = Database(sys.argv[1])
Path(sys.argv[2] + "." + sys.argv[3]).touch()  # imported: ready
while not Path(sys.argv[2]).exists():
    time.sleep(0.01)
upgrade(db)
"""


def test_processes_starting_together_migrate_once(tmp_path, database_url):
    """`rolah serve`, its API and `rolah worker`s may all start at once on a fresh database:
    each upgrade waits for the one running (SQLite's write lock; PostgreSQL's advisory lock)
    instead of creating the same tables twice."""
    url, go = _url(tmp_path, database_url), tmp_path / "go"
    procs = [
        subprocess.Popen([sys.executable, "-c", MIGRATE_ON_CUE, url, str(go), str(i)], cwd=ROOT)
        for i in range(4)
    ]
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("go.*"))) < len(procs) and time.monotonic() < deadline:
        time.sleep(0.05)
    go.touch()  # all four wait for this cue
    codes = [p.wait(timeout=120) for p in procs]
    assert codes == [0, 0, 0, 0]
    db = Database(url)
    with db.engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM alembic_version")).scalar() == 1
    db.dispose()
