"""Fixtures: `service`, a real `rolah serve` on a temp data dir (tests/helpers/service.py);
`server`, a PostgreSQL server of the test's own (tests/helpers/postgres.py), for tests that
restart it or must not share it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.helpers import postgres
from tests.helpers.service import (
    Service,
    start_service,
    stop_service,
)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    base = tmp_path_factory.mktemp("service")
    svc = start_service(base / "data", base / "serve.log")
    try:
        yield svc
    finally:
        stop_service(svc)


@pytest.fixture
def server() -> Iterator[postgres.PgServer]:
    pg = postgres.start_server()
    try:
        yield pg
    finally:
        postgres.stop_server(pg)
