"""In the browser, against a real server and worker: the runs comparison and the env select.

Three tiny training jobs of different lengths run to the end; the comparison
view, reached from the dashboard's nav, picks them; each of its charts
(undisturbed return, worst-k mean, herd spread) draws one line per run whose
points are the API's metrics of that run, and the legend names each run. The
page's address names the runs, so opening it afresh shows the same. The
submit form's env field is a select of exactly the supported envs.
"""

from __future__ import annotations

import json
from functools import partial
from typing import Any

import httpx
import pytest

from tests.helpers.browser import SCREENSHOTS
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import Service, get_job, wait_for
from worker.rl.env_catalog import ENV_SPECS

RUNS = [  # (name, method, seed, iterations): lengths differ, so the point counts do
    ("alpha", "rolah", 0, 3),
    ("beta", "rolah", 1, 4),
    ("gamma", "rap", 2, 5),  # rap selects no worst-k: no worst-k mean to draw
]
METRICS = {
    "undisturbed_return": lambda d: d["undisturbed_return"],
    "worst_k_mean": lambda d: d["worst_k_mean"],
    "herd_spread": lambda d: d["herd"]["spread"],
}


def finished(c: httpx.Client, job_id: int) -> str:
    """The job's status once it has ended, else ""."""
    status: str = get_job(c, job_id)["status"]
    return "" if status in ("queued", "running") else status


def submit_runs(service: Service) -> dict[int, list[dict[str, Any]]]:
    """The RUNS as jobs, run to success: each job id's metric records from the API."""
    with service.client() as c:
        ids = []
        for name, method, seed, iterations in RUNS:
            config = {**TINY_TRAIN, "method": method, "seed": seed, "iterations": iterations}
            r = c.post("/api/v1/jobs", json={"kind": "train", "name": name, "config": config})
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        for job_id in ids:
            status = wait_for(partial(finished, c, job_id), 300, f"job {job_id} to end", every=1.0)
            assert status == "succeeded", get_job(c, job_id)["error"]
        return {j: c.get(f"/api/v1/jobs/{j}/metrics?after=0").json()["items"] for j in ids}


def open_dashboard(page: Any, service: Service) -> None:
    page.goto(service.base + "/")
    page.fill("#token", service.token)
    page.click("#token-form button")
    page.wait_for_selector("[data-loc='config.env_id']")


def drawn(page: Any, metric: str) -> dict[int, list[list[float]]]:
    series = json.loads(page.get_attribute(f"#cmp-{metric}", "data-series") or "[]")
    return {int(s["key"]): s["points"] for s in series}


def expected(records: dict[int, list[dict[str, Any]]], metric: str) -> dict[int, list[list[float]]]:
    """The (iteration, value) points of each job, where the value is a number."""
    get = METRICS[metric]
    points = {j: [[r["iteration"], get(r["data"])] for r in rows] for j, rows in records.items()}
    return {j: [p for p in pts if isinstance(p[1], float)] for j, pts in points.items()}


def test_the_env_field_is_a_select_of_the_supported_envs(page: Any, service: Service) -> None:
    open_dashboard(page, service)
    tag, options = page.eval_on_selector(
        "[data-loc='config.env_id']", "e => [e.tagName, [...e.options].map((o) => o.value)]"
    )
    with service.client() as c:
        schema = c.get("/openapi.json").json()["components"]["schemas"]["TrainSpec"]
    assert tag == "SELECT"
    assert options == list(ENV_SPECS) == schema["properties"]["env_id"]["enum"]
    page.select_option("[data-loc='config.env_id']", "Walker2d-v5")
    page.fill("[data-loc='config.iterations']", "0")  # refused: nothing is queued
    page.click("#submit")
    page.wait_for_selector("[data-error-for='config.iterations']:not(:empty)", timeout=10_000)


@pytest.mark.slow  # about a minute; CI runs it (-m "slow or not slow")
def test_the_comparison_overlays_the_picked_runs_curves(page: Any, service: Service) -> None:
    records = submit_runs(service)
    ids = list(records)
    open_dashboard(page, service)
    page.click("nav a[data-page='page-compare']")
    page.wait_for_selector("#page-compare:not([hidden]) #compare-pick tbody tr")
    for n, job_id in enumerate(ids, start=1):
        page.check(f"#compare-pick input[data-pick='{job_id}']")
        page.wait_for_function(f"document.querySelectorAll('#compare-legend span').length === {n}")
        page.wait_for_selector(f"#compare-pick input[data-pick='{job_id}']:checked")
    assert page.evaluate("location.hash") == "#/compare?jobs=" + ",".join(map(str, ids))
    check_drawn(page, records)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SCREENSHOTS / "compare-view.png"), full_page=True)

    linked = page.context.new_page()  # the address alone brings the same comparison back
    try:
        linked.goto(page.url)
        assert "token" not in linked.url
        check_drawn(linked, records)
    finally:
        linked.close()


def lines_are(page: Any, metric: str, want: dict[int, list[list[float]]]) -> bool:
    return drawn(page, metric) == want


def check_drawn(page: Any, records: dict[int, list[dict[str, Any]]]) -> None:
    """One line per run in every chart, its points the API's; a legend entry naming each run."""
    for metric in METRICS:
        want = expected(records, metric)
        wait_for(partial(lines_are, page, metric, want), 30, f"the {metric} chart's lines")
    lengths = [len(points) for points in drawn(page, "undisturbed_return").values()]
    assert lengths == [r[3] for r in RUNS]
    assert [len(points) for points in drawn(page, "worst_k_mean").values()] == [3, 4, 0]
    for job_id, (name, method, seed, _) in zip(records, RUNS, strict=True):
        text = page.inner_text(f"#compare-legend span[data-job='{job_id}']")
        assert text == f"job {job_id} · {name} · {method} · seed {seed} · Hopper-v5"
