"""Alembic migrations of the service database (`server.db.upgrade` runs them)."""
