"""A real `rolah serve` (API + 1 worker) and headless Debian Chromium driven by Playwright.

Skips, saying why, without /usr/bin/chromium or the playwright package
(scripts/setup.sh installs both). Chromium renders WebGL through SwiftShader
with the flags of CHROMIUM_ARGS below; `--use-gl=swiftshader`
would break it. Screenshots go to $ROLAH_SCREENSHOTS (the README's are refreshed with
`ROLAH_SCREENSHOTS=docs/img ./scripts/test.sh tests/e2e`), else to a temp folder, so a
test run leaves the tracked images alone.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.acceptance.conftest import Service, start_service, stop_service

CHROMIUM = Path("/usr/bin/chromium")
SCREENSHOTS = Path(os.environ.get("ROLAH_SCREENSHOTS") or Path(tempfile.gettempdir()) / "rolah-e2e")
LIVE_ENV = {"ROLAH_LIVE_RENDER_EVERY": "2", "ROLAH_LIVE_STEPS": "60"}


CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""--user-data-dir=FRESH is Playwright's `user_data_dir` (it refuses the flag itself)."""


def start(data_dir: Path, log_path: Path) -> Service:
    flags = ["--lease-seconds", "10", "--grace", "10"]
    return start_service(data_dir, log_path, workers=1, flags=flags, extra_env=LIVE_ENV)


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


def launch(p: Any, profile: Path) -> Any:
    """A Chromium context on a fresh profile directory."""
    return p.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(CHROMIUM),
        headless=True,
        args=CHROMIUM_ARGS,
        viewport={"width": 1400, "height": 1000},
    )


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
