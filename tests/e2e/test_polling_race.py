"""The job page's polling under slow answers and quick job switches (frontend_static/app.js).

A real `rolah serve` with no worker, two jobs whose metrics the test writes
(job A's values are 1000 + iteration, job B's 2000 + iteration), and Chromium
whose metrics requests the test holds with `page.route` and releases later.
The page must send one metrics request at a time, and whatever a held answer
brings after the user moved on must not reach the chart (`#curves`
data-iterations) or the tables: no iteration twice, nothing of the other job.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import insert

from server import jobqueue
from server.db import Database
from server.models import Metric
from tests.helpers.browser import CHROMIUM
from tests.helpers.service import Service, start_service, stop_service

ITERATIONS = {"A": 40, "B": 25}
BASE = {"A": 1000.0, "B": 2000.0}


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """This module's server: no worker, so the jobs stay as the test wrote them."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: the browser tests need Debian's chromium")
    pytest.importorskip("playwright", reason="the browser tests need playwright (pip)")
    base = tmp_path_factory.mktemp("race")
    svc = start_service(base / "data", base / "serve.log", workers=0, flags=["--grace", "2"])
    try:
        yield svc
    finally:
        stop_service(svc)


@pytest.fixture(scope="module")
def jobs(service: Service) -> dict[str, int]:
    """Jobs A and B with their metrics, written straight into the server's database."""
    db = Database(f"sqlite:///{(service.data_dir / 'rolah.db').resolve()}")
    ids: dict[str, int] = {}
    try:
        for name, n in ITERATIONS.items():
            job, _ = jobqueue.enqueue(db, "train", {"iterations": n}, name=f"job {name}")
            ids[name] = job.id
            now = time.time()
            rows = [
                {
                    "job_id": job.id,
                    "iteration": i,
                    "attempt": 1,
                    "created_at": now,
                    "data": metric(BASE[name] + i),
                }
                for i in range(1, n + 1)
            ]
            with db.write() as s:
                s.execute(insert(Metric), rows)
    finally:
        db.dispose()
    return ids


def metric(value: float) -> dict[str, Any]:
    return {
        "undisturbed_return": value,
        "worst_k_mean": value,
        "adversary_returns": [value, value + 0.5],
        "worst_k": [0],
    }


class Held:
    """Holds the metrics requests of the jobs in `jobs` until `release`; passes the rest."""

    def __init__(self, page: Any, ids: dict[str, int]) -> None:
        self.ids, self.jobs = ids, set[str]()
        self.routes: list[tuple[str, Any]] = []
        self.requests: list[str] = []
        page.route(re.compile(r"/api/v1/jobs/\d+/metrics"), self._handle)

    def _handle(self, route: Any) -> None:
        url = route.request.url
        self.requests.append(url)
        name = next(n for n, i in self.ids.items() if f"/jobs/{i}/metrics" in url)
        if name in self.jobs:
            self.routes.append((name, route))
        else:
            route.continue_()

    def held(self, name: str) -> int:
        return sum(1 for n, _ in self.routes if n == name)

    def release(self, order: str = "fifo") -> None:
        routes = self.routes if order == "fifo" else self.routes[::-1]
        self.routes = []
        for _, route in routes:
            route.continue_()


def wait_for(page: Any, predicate: Any, timeout: float, what: str) -> None:
    """Poll `predicate` while Playwright runs (route handlers are called in its calls only)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        page.wait_for_timeout(100)


def pause(page: Any, seconds: float) -> None:
    page.wait_for_timeout(seconds * 1000)


def open_job(page: Any, job_id: int) -> None:
    page.evaluate(f"location.hash = '#/jobs/{job_id}'")


def drawn(page: Any) -> list[int]:
    text = page.get_attribute("#curves", "data-iterations") or ""
    return [int(x) for x in text.split(",") if x]


def history_means(page: Any) -> list[float]:
    cells = page.locator("#worst-history tbody tr td:nth-child(3)").all_inner_texts()
    return [float(c) for c in cells]


def settled_on(page: Any, name: str, job_id: int) -> None:
    """The page shows job `name` exactly: every iteration once, only its values."""
    n = ITERATIONS[name]
    wait_for(page, lambda: drawn(page) == list(range(1, n + 1)), 15, f"job {name}'s {n} points")
    assert page.inner_text("#job-title").startswith(f"Job {job_id}: job {name}")
    expected = [BASE[name] + i for i in range(n, n - 15, -1)]
    assert history_means(page) == expected  # the last 15, newest first, all of this job
    ranking = page.locator("#ranking tbody tr td:nth-child(3)").all_inner_texts()
    assert [float(v) for v in ranking] == [BASE[name] + n, BASE[name] + n + 0.5]


def start_page(page: Any, service: Service) -> None:
    page.goto(service.base + "/")
    page.fill("#token", service.token)
    page.click("#token-form button")
    page.wait_for_selector("#jobs tbody tr")


@pytest.mark.slow  # about 15 s; CI runs it (-m "slow or not slow")
def test_a_slow_answer_for_the_previous_job_reaches_nothing(
    page: Any, service: Service, jobs: dict[str, int]
) -> None:
    held = Held(page, jobs)
    start_page(page, service)
    held.jobs = {"A"}
    open_job(page, jobs["A"])
    wait_for(page, lambda: held.held("A") == 1, 10, "job A's first metrics request")
    pause(page, 4.5)  # two more polling ticks while it is held
    assert held.held("A") == 1, "a second metrics request while the first was in flight"
    open_job(page, jobs["B"])
    settled_on(page, "B", jobs["B"])
    held.release()  # job A's answer arrives now, on job B's page
    pause(page, 2.5)
    settled_on(page, "B", jobs["B"])
    held.jobs = set()
    open_job(page, jobs["A"])
    settled_on(page, "A", jobs["A"])
    pause(page, 2.5)  # more ticks: new points only, none twice
    settled_on(page, "A", jobs["A"])


def test_switching_back_and_forth_with_answers_out_of_order(
    page: Any, service: Service, jobs: dict[str, int]
) -> None:
    held = Held(page, jobs)
    start_page(page, service)
    held.jobs = {"A", "B"}
    for name in ["A", "B", "A", "B", "A"]:
        open_job(page, jobs[name])
        wait_for(page, lambda n=name: held.held(n) >= 1, 10, f"a metrics request of job {name}")
    held.jobs = set()
    held.release(order="lifo")  # the newest first, the stale ones after it
    settled_on(page, "A", jobs["A"])
    pause(page, 2.5)
    settled_on(page, "A", jobs["A"])
    open_job(page, jobs["B"])
    settled_on(page, "B", jobs["B"])


def test_the_page_says_nothing_went_wrong(
    page: Any, service: Service, jobs: dict[str, int]
) -> None:
    """No unhandled rejection and no error in the console while switching quickly."""
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    start_page(page, service)
    for name in ["A", "B"] * 5:
        open_job(page, jobs[name])
        pause(page, 0.1)
    settled_on(page, "B", jobs["B"])
    assert page.is_hidden("#banner") and not problems, problems
