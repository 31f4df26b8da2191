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
from pathlib import Path
from typing import Any

from tests.helpers.service import Service, start_service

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


def launch(p: Any, profile: Path) -> Any:
    """A Chromium context on a fresh profile directory."""
    return p.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(CHROMIUM),
        headless=True,
        args=CHROMIUM_ARGS,
        viewport={"width": 1400, "height": 1000},
    )
