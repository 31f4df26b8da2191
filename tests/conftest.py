"""Suite-wide: the `promise` marker's report and the `figures` fixture (docs/promises.md).

`pytest --promise-report FILE` writes, for every test marked `@pytest.mark.promise(n, ...)`,
its outcome, duration and the figures it recorded with `figures.record(name, value)`
(faults injected, bad inputs tried, load held). `scripts/promise_table.py` turns that
into the promise table.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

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
        "finished_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "tests": sorted(reports.values(), key=lambda e: e["nodeid"]),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=1) + "\n")
