"""Fixtures: a real `rolah serve` and headless Chromium (tests/helpers/browser.py says how)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from tests.helpers.browser import CHROMIUM, launch, start
from tests.helpers.service import Service, stop_service


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: the browser tests need Debian's chromium")
    pytest.importorskip("playwright", reason="the browser tests need playwright (pip)")
    base = tmp_path_factory.mktemp("e2e")
    svc = start(base / "data", base / "serve.log")
    try:
        yield svc
    finally:
        stop_service(svc)


@pytest.fixture(scope="module")
def browser(service: Service, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A persistent Chromium context (its fresh profile is the --user-data-dir)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = launch(p, tmp_path_factory.mktemp("chromium-profile"))
        try:
            yield context
        finally:
            context.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    pg = browser.new_page()
    try:
        yield pg
    finally:
        pg.close()
