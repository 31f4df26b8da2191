"""No secret in a URL or a log: the whole of a browser session, searched for the token.

A real `rolah serve` (API + 1 worker, its stdout and stderr captured, as a user's
terminal or a service manager would), Chromium on a fresh profile: paste the
token, download a checkpoint, open a finished job's 3D replay and a running
job's live view, follow one old `?token=` link. Then every URL the browser
requested (pages, fetches, websockets, downloads), every page's address, the
profile's history database, the server's output and every file of its data dir
but the token file are searched for the token, and none has it.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers.browser import CHROMIUM, launch, start
from tests.helpers.service import Service, get_job, stop_service, submit_train, wait_for

TINY = {
    "herd_size": 3,
    "worst_k": 1,
    "batch_size": 200,
    "adversary_batch_size": 100,
    "envs_per_adversary": 2,
    "horizon": 100,
    "hidden_sizes": [16, 16],
}


@pytest.fixture
def run(tmp_path: Path) -> Iterator[tuple[Service, Path]]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: the browser tests need Debian's chromium")
    pytest.importorskip("playwright", reason="the browser tests need playwright (pip)")
    svc = start(tmp_path / "data", tmp_path / "serve.log")
    try:
        yield svc, tmp_path
    finally:
        stop_service(svc)


class Seen:
    """Every URL a browser context requested or showed."""

    def __init__(self, context: Any) -> None:
        self.urls: list[str] = []
        context.on("request", lambda r: self.urls.append(r.url))
        context.on("page", self.watch)
        for page in context.pages:
            self.watch(page)

    def watch(self, page: Any) -> None:
        page.on("websocket", lambda ws: self.urls.append(ws.url))
        page.on("framenavigated", lambda f: self.urls.append(f.url))
        page.on("download", lambda d: self.urls.append(d.url))


def history_urls(profile: Path) -> list[str]:
    """The URLs of Chromium's history database (read after the browser closed)."""
    found: list[str] = []
    for db in profile.rglob("History"):
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
            found += [r[0] for r in conn.execute("SELECT url FROM urls")]
            found += [r[0] for r in conn.execute("SELECT url FROM downloads_url_chains")]
            found += [r[0] for r in conn.execute("SELECT tab_url FROM downloads")]
    return found


def finished(job: dict[str, Any]) -> bool:
    assert job["status"] in ("queued", "running", "succeeded"), job.get("error")
    return bool(job["status"] == "succeeded")


def files_with(root: Path, secret: str, skip: set[Path]) -> list[str]:
    needle = secret.encode()
    return [
        str(p)
        for p in root.rglob("*")
        if p.is_file() and p not in skip and needle in p.read_bytes()
    ]


@pytest.mark.slow  # about 60 s; CI runs it (-m "slow or not slow")
def test_the_token_is_in_no_url_and_no_log(run: tuple[Service, Path]) -> None:
    from playwright.sync_api import sync_playwright

    service, base = run
    with service.client() as c:
        short = submit_train(c, {**TINY, "iterations": 3, "checkpoint_interval": 3})["id"]
        long = submit_train(c, {**TINY, "iterations": 200, "checkpoint_interval": 5})["id"]
        wait_for(lambda: finished(get_job(c, short)), 180, "the short job to succeed")
        wait_for(lambda: get_job(c, long)["status"] == "running", 60, "the long job to run")

    profile = base / "chromium-profile"
    pages: list[str] = []
    with sync_playwright() as p:
        context = launch(p, profile)
        seen = Seen(context)
        page = context.pages[0] if context.pages else context.new_page()
        page.goto(service.base + "/")
        page.fill("#token", service.token)
        page.click("#token-form button")
        page.wait_for_selector(f"#jobs tr[data-job='{short}']")

        page.click(f"#jobs tr[data-job='{short}']")
        page.wait_for_selector("#checkpoints li a", timeout=30_000)
        with page.expect_download() as download:
            page.click("#checkpoints li a")
        assert Path(download.value.path()).stat().st_size > 1000  # the checkpoint itself
        page.wait_for_selector("#job-replay:not([hidden])")
        with page.expect_popup() as popup:
            page.click("#job-replay")
        replay = popup.value
        replay.wait_for_selector("canvas", timeout=30_000)
        assert "playbackPath=" in replay.url
        pages.append(replay.url)

        page.goto(f"{service.base}/#/jobs/{long}")
        page.wait_for_selector("#job-live:not([hidden])", timeout=30_000)
        with page.expect_popup() as popup:
            page.click("#job-live")
        live = popup.value
        live.get_by_text("Herd ranking").wait_for(timeout=60_000)
        pages.append(live.url)
        hrefs = page.eval_on_selector_all("[href], [src]", "els => els.map(e => e.href || e.src)")
        pages += [pg.url for pg in context.pages] + hrefs
        context.close()

    # an old link with the token in its query: accepted, and redacted from the access log
    with httpx.Client(follow_redirects=True, timeout=30) as browserless:
        old = browserless.get(f"{service.base}/jobs/{long}/live/?token={service.token}")
    assert old.status_code == 200 and "token=" not in str(old.url)
    with service.client() as c:
        c.post(f"/api/v1/jobs/{long}/cancel")
    stop_service(service)  # its last lines written
    log = service.log()

    token = service.token
    assert f"/jobs/{long}/live/?token=[redacted]" in log
    assert "alembic" not in log and f"http://127.0.0.1:{service.port}/" in log
    assert len(seen.urls) > 20 and any("/live/" in u for u in seen.urls)
    assert any(u.startswith("ws://") for u in seen.urls)  # the live view's websocket
    leaks = {
        "requested or shown URLs": [u for u in seen.urls + pages if token in u],
        "browser history": [u for u in history_urls(profile) if token in u],
        "server output": [line for line in log.splitlines() if token in line],
        "data dir": files_with(service.data_dir, token, {service.data_dir / "token"}),
    }
    assert not any(leaks.values()), leaks
    assert history_urls(profile), "the history database was not found or is empty"
