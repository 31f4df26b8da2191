"""The `service` fixture: a real `rolah serve` on a temp data dir (tests/helpers/service.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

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
