"""In the browser, against a real server and worker: the dashboard and the live view.

Submit a training job from the form, see its progress advance, open its live
view (herd panel lists m adversaries whose values change, the scene canvas
renders, a rollout frame arrives), cancel it; a field error for an invalid
value; a finished job's rollout video. Screenshots go to $ROLAH_SCREENSHOTS (tests/e2e/conftest.py).
"""

from __future__ import annotations

import io
import re
import time
from typing import Any

import httpx
import numpy as np
import pytest

from tests.helpers.browser import SCREENSHOTS
from tests.helpers.service import Service, wait_for

M = 3
FORM = {
    "herd_size": str(M),
    "worst_k": "1",
    "iterations": "200",
    "batch_size": "200",
    "adversary_batch_size": "100",
    "envs_per_adversary": "2",
    "horizon": "100",
    "hidden_sizes": "16, 16",
    "checkpoint_interval": "5",
}
TINY = {k: (int(v) if k != "hidden_sizes" else [16, 16]) for k, v in FORM.items()}


def open_dashboard(page: Any, service: Service) -> None:
    page.goto(service.base + "/")
    page.fill("#token", service.token)
    page.click("#token-form button")
    page.wait_for_selector("[data-loc='config.iterations']")


def fill_train_form(page: Any, values: dict[str, str]) -> None:
    for key, value in values.items():
        page.fill(f"[data-loc='config.{key}']", value)


def progress_of(page: Any, job_id: int) -> int:
    text = page.inner_text(f"#jobs tr[data-job='{job_id}'] td:nth-child(5)")
    match = re.search(r"(\d+)/\d+", text)
    return int(match.group(1)) if match else 0


HERD_ROW = re.compile(r"^\d+ adversary \d+ -?[\d.]+")


def herd_values(page: Any) -> list[str]:
    """The rows of the herd ranking: "rank adversary i return [★]" (not the chart legend)."""
    rows = [" ".join(r.split()) for r in page.locator("tr").all_inner_texts()]
    return [r for r in rows if HERD_ROW.match(r)]


def canvas_pixels(page: Any) -> np.ndarray:
    """A screenshot of the largest canvas on the page (the 3D scene)."""
    import imageio.v2 as imageio

    canvases = page.locator("canvas")
    sizes = [(c.bounding_box() or {"width": 0, "height": 0}) for c in canvases.all()]
    largest = max(range(len(sizes)), key=lambda i: sizes[i]["width"] * sizes[i]["height"])
    return np.asarray(imageio.imread(io.BytesIO(canvases.nth(largest).screenshot())))


def test_an_invalid_value_shows_the_servers_error_next_to_its_field(
    page: Any, service: Service
) -> None:
    open_dashboard(page, service)
    fill_train_form(page, {"iterations": "0", "herd_size": "2", "worst_k": "1"})
    page.click("#submit")
    error = page.locator("[data-error-for='config.iterations']")
    error.wait_for(state="visible", timeout=10_000)
    assert "greater than or equal to 1" in error.inner_text()
    assert "rejected (HTTP 422)" in page.inner_text("#submit-state")
    fill_train_form(page, {"iterations": "5", "herd_size": "2", "worst_k": "4"})
    page.click("#submit")
    page.wait_for_function(
        "document.querySelector(\"[data-error-for='config.worst_k']\").textContent.length > 0"
    )
    assert page.inner_text("[data-error-for='config.iterations']") == ""
    page.click(".tab[data-kind='evaluate']")
    page.fill("[data-loc='checkpoint_id']", "999999")
    page.fill("[data-loc='tests.episodes']", "2")
    page.click("#submit")
    error = page.locator("[data-error-for='checkpoint_id']")
    error.wait_for(state="visible", timeout=10_000)
    assert "no checkpoint with id 999999" in error.inner_text()
    with service.client() as c:
        assert c.get("/api/v1/jobs").json()["count"] == 0


@pytest.mark.slow  # about 45 s; CI runs it (-m "slow or not slow")
def test_submit_watch_progress_and_the_live_view_then_cancel(page: Any, service: Service) -> None:
    open_dashboard(page, service)
    fill_train_form(page, FORM)
    page.fill("#f-name", "browser test")
    page.click("#submit")
    page.wait_for_selector("#submit-state:has-text('queued')", timeout=10_000)
    job_id = int(re.findall(r"job (\d+)", page.inner_text("#submit-state"))[0])
    wait_for(lambda: progress_of(page, job_id) >= 1, 120, "progress in the job list")
    first = progress_of(page, job_id)
    wait_for(lambda: progress_of(page, job_id) > first, 60, "progress to advance")
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SCREENSHOTS / "dashboard.png"))

    page.click(f"#jobs tr[data-job='{job_id}']")
    page.wait_for_selector("#job-live:not([hidden])", timeout=30_000)
    page.wait_for_function(f"document.querySelectorAll('#ranking tbody tr').length === {M}")
    page.wait_for_selector("#checkpoints li", timeout=60_000)
    page.screenshot(path=str(SCREENSHOTS / "job-page.png"))
    live = page.context.new_page()
    try:
        check_live_view(live, service, page.get_attribute("#job-live", "href"))
    finally:
        live.close()

    page.click("#job-cancel")
    page.wait_for_selector("#job-status:has-text('cancel')", timeout=15_000)
    with service.client() as c:
        wait_for(
            lambda: c.get(f"/api/v1/jobs/{job_id}").json()["status"] == "cancelled",
            60,
            "the job to be cancelled",
        )


def check_live_view(live: Any, service: Service, href: str) -> None:
    live.goto(service.base + href)
    assert href.startswith("/jobs/") and "token=" not in href  # the cookie carries the token
    live.get_by_text("Herd ranking").wait_for(timeout=60_000)
    wait_for(lambda: len(herd_values(live)) == M, 30, f"{M} adversaries in the herd panel")
    before = herd_values(live)
    wait_for(lambda: herd_values(live) != before, 60, "the herd values to change")
    frame = live.locator("img[src^='blob:']").first
    frame.wait_for(timeout=60_000)
    wait_for(lambda: frame.evaluate("img => img.naturalWidth") == 240, 30, "a 240 px frame")
    pixels = canvas_pixels(live)
    assert pixels.shape[0] > 100 and pixels[..., :3].std() > 5, "the scene canvas is blank"
    time.sleep(1.0)
    live.screenshot(path=str(SCREENSHOTS / "live-view.png"))


@pytest.mark.slow  # about 30 s; CI runs it (-m "slow or not slow")
def test_a_finished_job_has_its_rollout_video_and_recording(page: Any, service: Service) -> None:
    config = {**TINY, "iterations": 3, "checkpoint_interval": 3}
    with service.client() as c:
        r = c.post("/api/v1/jobs", json={"kind": "train", "config": config})
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        wait_for(
            lambda: c.get(f"/api/v1/jobs/{job_id}").json()["status"] == "succeeded",
            180,
            "the short job to succeed",
        )
        names = {a["name"] for a in c.get(f"/api/v1/jobs/{job_id}/artifacts").json()}
        assert {"rollout.mp4", "rollout.viser"} <= names
        assert c.get(f"/jobs/{job_id}/live/").status_code == 404  # no live view once finished
    open_dashboard(page, service)
    page.goto(f"{service.base}/#/jobs/{job_id}")
    page.wait_for_selector("#media video[src^='blob:']", timeout=30_000)
    assert page.locator("#checkpoints li").count() >= 1
    assert httpx.get(f"{service.base}/jobs/{job_id}/live/").status_code == 401
    assert httpx.get(f"{service.base}/jobs/{job_id}/replay/").status_code == 401
    replay = page.context.new_page()
    try:
        replay.goto(service.base + page.get_attribute("#job-replay", "href"))
        assert "playbackPath=" in replay.url and "token=" not in replay.url
        replay.wait_for_selector("canvas", timeout=30_000)
        wait_for(lambda: canvas_pixels(replay)[..., :3].std() > 5, 30, "the replay to draw")
    finally:
        replay.close()
