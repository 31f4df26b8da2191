"""Suite-wide: the database backend, the `promise` marker's report and the `figures` fixture.

`pytest --backend postgresql` (or ROLAH_TEST_BACKEND=postgresql) runs every fixture that
makes a database, and every `rolah serve` a test starts, on a fresh PostgreSQL database of a
temp server started for the session (tests/helpers/postgres.py; ROLAH_TEST_PG_URL names a
running server's admin URL instead). The default is SQLite, a file per test. Tests about one
backend itself carry `@pytest.mark.sqlite_only` or `@pytest.mark.postgresql_only`.

`pytest --promise-report FILE` writes, for every test marked `@pytest.mark.promise(n, ...)`,
its outcome, duration and the figures it recorded with `figures.record(name, value)`
(faults injected, bad inputs tried, load held). `scripts/promise_table.py` turns that
into the promise table.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import postgres

BACKENDS = ("sqlite", "postgresql")

_REPORTS: dict[str, dict[str, Any]] = {}  # nodeid -> outcome of a promise test


class Figures:
    """Measured figures of one test, reported with its outcome."""

    def __init__(self, item: pytest.Item) -> None:
        self.item = item

    def record(self, name: str, value: Any) -> None:
        self.item.user_properties.append((f"figure:{name}", value))


@pytest.fixture
def figures(request: pytest.FixtureRequest) -> Figures:
    return Figures(request.node)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--promise-report", default=None, help="write the promise tests' outcomes as JSON here"
    )
    parser.addoption(
        "--backend",
        choices=BACKENDS,
        default=os.environ.get("ROLAH_TEST_BACKEND", "sqlite"),
        help="the database the tests' services use (default sqlite; ROLAH_TEST_BACKEND)",
    )


def pytest_configure(config: pytest.Config) -> None:
    for backend in BACKENDS:
        config.addinivalue_line(
            "markers", f"{backend}_only: a test about {backend} itself; skipped on the other"
        )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    backend = config.getoption("--backend")
    if backend != "sqlite":  # a test that touches no database runs once, on SQLite's pass
        dropped = [i for i in items if i.get_closest_marker("no_database")]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
            items[:] = [i for i in items if not i.get_closest_marker("no_database")]
    for item in items:
        for other in BACKENDS:
            if other != backend and item.get_closest_marker(f"{other}_only"):
                item.add_marker(pytest.mark.skip(reason=f"about {other}; --backend {backend}"))


@pytest.fixture(scope="session", autouse=True)
def database_server(request: pytest.FixtureRequest) -> Iterator[str | None]:
    """Under --backend postgresql: the session's server (its admin URL); None on SQLite."""
    if request.config.getoption("--backend") != "postgresql":
        yield None
        return
    given = os.environ.get("ROLAH_TEST_PG_URL")
    server = None if given else postgres.start_server()
    admin = given or (server.admin_url if server else "")
    postgres.use(admin)
    try:
        yield admin
    finally:
        postgres.drop_created()
        postgres.use(None)
        if server is not None:
            postgres.stop_server(server)


@pytest.fixture
def database_url(
    request: pytest.FixtureRequest, database_server: str | None
) -> Iterator[str | None]:
    """The test's own database: a fresh PostgreSQL one (dropped after), or None on SQLite
    (Settings' default, a file in the data dir)."""
    url = postgres.fresh_database(request.node.name)
    yield url
    if url is not None:
        postgres.drop_database(url)


def promises_of(item: pytest.Item) -> list[int]:
    return sorted({int(n) for m in item.iter_markers("promise") for n in m.args})


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Record the call phase (or a failed/skipped setup) of each promise test."""
    if report.when != "call" and report.outcome == "passed":
        return
    props = dict(report.user_properties)
    if "promises" not in props:
        return
    entry = {
        "nodeid": report.nodeid,
        "promises": props["promises"],
        "outcome": report.outcome,
        "duration_s": round(report.duration, 2),
        "figures": {k[7:]: v for k, v in report.user_properties if k.startswith("figure:")},
    }
    _REPORTS.setdefault(report.nodeid, entry)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    numbers = promises_of(item)
    if numbers:
        item.user_properties.append(("promises", numbers))


def pytest_sessionfinish(session: pytest.Session) -> None:
    path = session.config.getoption("--promise-report")
    if not path:
        return
    reports = _REPORTS
    data = {
        "format": "rolah-promise-report",
        "backend": session.config.getoption("--backend"),
        "finished_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "tests": sorted(reports.values(), key=lambda e: e["nodeid"]),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=1) + "\n")
