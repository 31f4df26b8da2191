"""The migrated schema is the models' schema; the server migrates at start."""

from __future__ import annotations

from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from server.db import Database, upgrade
from server.models import Base
from server.settings import Settings

MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations" / "versions"


def test_migrated_schema_matches_models(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'm.db'}")
    upgrade(db)
    with db.engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        diffs = compare_metadata(context, Base.metadata)
    assert diffs == []
    db.dispose()


def test_upgrade_is_idempotent_and_downgrade_empties(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'm.db'}")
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


def test_app_start_migrates_a_fresh_data_dir(tmp_path):
    from fastapi.testclient import TestClient

    from server.app import create_app

    settings = Settings(data_dir=tmp_path / "fresh", token="t" * 20)
    with TestClient(create_app(settings, run_reaper=False)) as c:
        assert c.get("/api/v1/health").json()["database"] == "ok"
    tables = set(inspect(Database(settings.resolved_database_url).engine).get_table_names())
    assert {"jobs", "job_events", "metrics", "checkpoints", "artifacts", "workers"} <= tables
