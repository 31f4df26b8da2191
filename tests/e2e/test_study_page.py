"""In the browser, against a real server and two workers: the dashboard's study pages.

studies/smoke.json, on two envs, goes to the service over HTTP; the study page, reached
from the nav's Studies list, shows Table 1 while the study runs with its unfinished cells
marked pending (their done/total seeds are the API's evaluate steps), then, once every
step succeeded, every cell with n = 2 and the mean and interval of the API's report.json,
each linking to the train jobs of its env and method; the cross-validation table the same
way; the tests of ROLAH against RARL per env and across the two envs, each cell the
report's difference, interval, adjusted p and verdict (frontend_static/study_tests.js); a
row per step with its job; the report's files (a download equal to the API's file) and its
figures inline; no token in any address the page asks for. The Cancel button cancels a
study, and a late answer for a study the user left must not paint the next one
(frontend_static/studies.js). The spec form shows a 422's field path. The finished page's
screenshot is docs/img/study-page.png (tests/helpers/browser.py: ROLAH_SCREENSHOTS=docs/img).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers.browser import CHROMIUM, LIVE_ENV, SCREENSHOTS
from tests.helpers.configs import GAP_EVALUATE
from tests.helpers.service import Service, start_service, stop_service, wait_for

SMOKE = Path(__file__).resolve().parents[2] / "studies" / "smoke.json"
FINISH_S = 300  # the smoke study takes 30-60 s on two free cores; a busy machine is slower
TABLES = {"evaluate": "#study-table", "cross": "#study-cross"}

CELLS_JS = """node => [...node.querySelectorAll('td[data-column]')].map((td) => ({
  env: td.dataset.env, row: td.dataset.row, column: td.dataset.column,
  mean: td.dataset.mean ?? null, n: td.dataset.n ?? null, lower: td.dataset.lower ?? null,
  upper: td.dataset.upper ?? null, done: Number(td.dataset.done), total: Number(td.dataset.total),
  pending: td.classList.contains('pending'),
  mark: (td.querySelector('.pending-mark') || {}).textContent || '',
  runs: [...td.querySelectorAll('.runs a[data-job]')].map((a) => a.getAttribute('href')),
}))"""


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """This module's server: two workers, so the study's independent steps run side by side."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not found: the browser tests need Debian's chromium")
    pytest.importorskip("playwright", reason="the browser tests need playwright (pip)")
    base = tmp_path_factory.mktemp("studies")
    flags = ["--lease-seconds", "10", "--grace", "10"]
    svc = start_service(
        base / "data", base / "serve.log", workers=2, flags=flags, extra_env=LIVE_ENV
    )
    try:
        yield svc
    finally:
        stop_service(svc)


def smoke(**changes: Any) -> dict[str, Any]:
    spec: dict[str, Any] = json.loads(SMOKE.read_text())
    return {**spec, **changes}


def submit(c: httpx.Client, spec: dict[str, Any]) -> dict[str, Any]:
    r = c.post("/api/v1/studies", json=spec)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


ENVS = ["Hopper-v5", "Walker2d-v5"]  # two envs, so the report has its tests across envs


@pytest.fixture(scope="module")
def smoke_study(service: Service) -> int:
    """studies/smoke.json on two envs, submitted over HTTP (its id); the tests wait for it."""
    with service.client() as c:
        return int(submit(c, smoke(envs=ENVS))["id"])


def get_study(c: httpx.Client, study_id: int) -> dict[str, Any]:
    body: dict[str, Any] = c.get(f"/api/v1/studies/{study_id}").json()
    return body


def fully_reported(c: httpx.Client, study_id: int) -> dict[str, Any] | None:
    """The study once every step has ended and its report counts them all, else None."""
    s = get_study(c, study_id)
    if s["status"] in ("queued", "running") or s["report_steps"] < s["progress"]["done"]:
        return None
    return s


def wait_finished(service: Service, study_id: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """The succeeded study (with its steps) and its final GET /report answer."""
    with service.client() as c:
        s = wait_for(lambda: fully_reported(c, study_id), FINISH_S, "the study to end", every=1.0)
        assert s["status"] == "succeeded", [(x["id"], x["status"]) for x in s["steps"]]
        report: dict[str, Any] = c.get(f"/api/v1/studies/{study_id}/report").json()
    return s, report


def open_dashboard(page: Any, service: Service) -> None:
    page.goto(service.base + "/")
    page.fill("#token", service.token)
    page.click("#token-form button")
    page.wait_for_selector("#page-list:not([hidden])")


def cells(page: Any, kind: str) -> list[dict[str, Any]]:
    found: list[dict[str, Any]] = page.eval_on_selector(TABLES[kind], CELLS_JS)
    return found


def seed_steps(
    steps: list[dict[str, Any]], kind: str, cell: dict[str, Any]
) -> list[dict[str, Any]]:
    """The steps of kind behind a cell: its env and method (and herd source for cross; a
    cross cell of a method against its own herds is that method's evaluations)."""
    source = cell["row"].removeprefix("cross_herd:") if kind == "cross" else None
    method = cell["column"].split(" ")[0]
    if source == method:
        kind, source = "evaluate", None
    return [
        s
        for s in steps
        if s["kind"] == kind
        and s["env_id"] == cell["env"]
        and s["method"] == method
        and (source is None or s["source"] == source)
    ]


def run_links(steps: list[dict[str, Any]], cell: dict[str, Any]) -> list[str]:
    trains = sorted(seed_steps(steps, "train", cell), key=lambda s: s["seed"])
    return [f"#/jobs/{s['job_id']}" for s in trains]


def test_a_bad_spec_shows_the_field_path_of_the_422(page: Any, service: Service) -> None:
    open_dashboard(page, service)
    page.click("nav a[data-page='page-studies']")
    page.wait_for_selector("#page-studies:not([hidden])")
    page.fill("#study-spec", "{not json")
    page.click("#study-submit")
    page.wait_for_selector("#study-errors li:has-text('not JSON')")
    bad = smoke(train={**smoke()["train"], "batch_size": 0})
    page.fill("#study-spec", json.dumps(bad))
    page.click("#study-submit")
    error = page.locator("#study-errors li[data-loc='train.batch_size']")
    error.wait_for(timeout=10_000)
    assert error.inner_text().startswith("train.batch_size: ")
    assert "rejected (HTTP 422)" in page.inner_text("#study-submit-state")


@pytest.mark.slow  # about a minute; CI runs it (-m "slow or not slow")
def test_the_study_page_fills_in_as_jobs_finish(
    page: Any, service: Service, smoke_study: int
) -> None:
    asked: list[str] = []
    page.on("request", lambda r: asked.append(r.url))
    open_dashboard(page, service)
    page.click("nav a[data-page='page-studies']")
    page.click(f"#studies tr[data-study='{smoke_study}']", timeout=10_000)
    assert page.evaluate("location.hash") == f"#/studies/{smoke_study}"
    assert page.get_attribute("nav a.active", "data-page") == "page-studies"
    page.wait_for_selector("#study-table td[data-column]", timeout=10_000)
    check_running(page, service, smoke_study)

    s, report = wait_finished(service, smoke_study)
    tables = {"evaluate": report["report"]["table"], "cross": report["report"]["cross_validation"]}
    for kind, want in (("evaluate", tables["evaluate"]), ("cross", tables["cross"]["table"])):
        wait_for(partial(shows, page, kind, want), 30, f"the {kind} table to show the report")
        check_finished(cells(page, kind), want, s["steps"], kind)
    check_steps(page, s["steps"])
    check_tests(page, report["report"])
    check_figures(page, report)
    assert page.inner_text("#study-status") == "succeeded"
    assert page.inner_text("#study-progress").startswith("24 of 24 steps done")
    assert page.locator("#study-cancel").is_hidden()
    check_download(page, service, smoke_study, "report.md")
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SCREENSHOTS / "study-page.png"), full_page=True)
    hrefs = page.eval_on_selector_all("a[href]", "as => as.map((a) => a.getAttribute('href'))")
    assert not [u for u in asked + hrefs if service.token in u or "token=" in u]


def check_running(page: Any, service: Service, study_id: int) -> None:
    """While the study runs, a cell whose evaluations have not all succeeded is marked pending
    with its done/total seeds, which are never ahead of the API's (read after the page)."""
    shown = cells(page, "evaluate")
    with service.client() as c:
        steps = get_study(c, study_id)["steps"]
    assert {cell["column"] for cell in shown} == {"rarl", "rolah"}
    for cell in shown:
        mine = seed_steps(steps, "evaluate", cell)
        succeeded = sum(s["status"] == "succeeded" for s in mine)
        assert cell["total"] == len(mine) == 2
        assert cell["done"] <= succeeded
        assert cell["pending"] == (cell["done"] < 2)
        assert cell["mark"] == (f"pending ({cell['done']}/2 seeds)" if cell["pending"] else "")
        assert cell["runs"] == run_links(steps, cell)
    assert any(cell["pending"] for cell in shown), "the study ended before the page showed it"


def expected(table: dict[str, Any]) -> dict[tuple[str, str, str], dict[str, Any] | None]:
    return {
        (row["env_id"], row["row"], column): row["cells"][column]
        for row in table["rows"]
        for column in table["columns"]
    }


def shows(page: Any, kind: str, table: dict[str, Any]) -> bool:
    """Whether the page's table has exactly the report's cells, with their means and n."""
    shown = cells(page, kind)
    got = {(c["env"], c["row"], c["column"]): (as_float(c["mean"]), c["n"]) for c in shown}
    want = {
        key: (None, None) if cell is None else (cell["mean"], str(cell["n"]))
        for key, cell in expected(table).items()
    }
    return got == want and not any(c["pending"] for c in shown)


def as_float(text: str | None) -> float | None:
    return None if text in (None, "null") else float(str(text))


def check_finished(
    shown: list[dict[str, Any]], table: dict[str, Any], steps: list[dict[str, Any]], kind: str
) -> None:
    want = expected(table)
    assert len(shown) == len(want) > 0
    own = [c for c in shown if c["row"] == f"cross_herd:{c['column']}"]
    assert len(own) == (2 * len(ENVS) if kind == "cross" else 0)  # the diagonal: RARL's, ROLAH's
    for cell in shown:
        api = want[(cell["env"], cell["row"], cell["column"])]
        assert not cell["pending"] and cell["mark"] == ""
        assert api is not None  # every agent against every herd, its own too (own_herd)
        assert cell["n"] == "2" and api["n"] == 2
        assert as_float(cell["mean"]) == api["mean"]
        assert (as_float(cell["lower"]), as_float(cell["upper"])) == (api["lower"], api["upper"])
        assert cell["done"] == cell["total"] == 2
        assert cell["runs"] == run_links(steps, cell) and len(cell["runs"]) == 2


def check_steps(page: Any, steps: list[dict[str, Any]]) -> None:
    rows = page.eval_on_selector_all(
        "#study-steps tbody tr",
        "trs => trs.map((tr) => [tr.dataset.step, ...[...tr.cells].slice(1, 4).map((td) =>"
        " td.textContent), tr.querySelector('a').getAttribute('href')])",
    )
    want = [
        [s["id"], s["kind"], "succeeded", str(s["attempt"]), f"#/jobs/{s['job_id']}"] for s in steps
    ]
    assert rows == want and len(rows) == 12 * len(ENVS)


TEST_CELLS_JS = """node => [...node.querySelectorAll('td[data-method]')].map((td) => ({
  env: td.dataset.env, row: td.dataset.row, method: td.dataset.method,
  diff: td.dataset.diff, lower: td.dataset.lower, upper: td.dataset.upper,
  p_adj: td.dataset.pAdj, verdict: td.dataset.verdict,
  significant: td.classList.contains('significant'),
  label: td.querySelector('.verdict').textContent,
}))"""


def shown_tests(page: Any, table: str) -> dict[tuple[str, str, str], dict[str, Any]]:
    found = page.eval_on_selector(table, TEST_CELLS_JS)
    return {(c["env"], c["row"], c["method"]): c for c in found}


def check_test_cells(page: Any, table: str, tests: list[dict[str, Any]]) -> None:
    """Every test of report.json's family is one cell of the page's table, with the report's
    difference, interval, adjusted p and verdict, marked where significant; no other cell."""
    shown = shown_tests(page, table)
    assert len(shown) == len(tests) > 0
    for t in tests:
        cell = shown[(t.get("env_id", ""), t["row"], t["method"])]
        assert as_float(cell["diff"]) == t["diff"]
        assert (as_float(cell["lower"]), as_float(cell["upper"])) == (
            t["diff_lower"],
            t["diff_upper"],
        )
        assert as_float(cell["p_adj"]) == t["p_adj"] and cell["label"] == t["label"]
        assert cell["significant"] == (t["significant"] is True)
        assert (
            cell["verdict"]
            == {True: "significant", False: "not", None: "untested"}[t["significant"]]
        )


def check_tests(page: Any, report: dict[str, Any]) -> None:
    """The tests of ROLAH against RARL: per env (both envs), across the two envs (each with
    two seeds a side, so every test has a p value) and no held-out herd (the study's
    cross-validation herds are RARL's and ROLAH's, so none is held out from both)."""
    per_env, across = report["comparisons"]["tests"], report["across_envs"]["tests"]
    assert {t["env_id"] for t in per_env} == set(ENVS) and {t["method"] for t in per_env} == {
        "rarl"
    }
    check_test_cells(page, "#study-tests", per_env)
    assert report["across_envs"]["envs"] == ENVS
    assert all(t["p_adj"] is not None and not t["left_out"] for t in across)
    check_test_cells(page, "#study-across", across)
    definition = report["across_envs"]["definition"]
    assert page.inner_text("#study-across-note") == definition[0].upper() + definition[1:]
    heads = page.eval_on_selector_all(
        "#study-tests th[data-method]", "ths => ths.map((th) => th.textContent)"
    )
    assert heads == ["ROLAH − RARL (1 adv)"]  # Table 1's labels
    assert not (report["cross_validation"].get("heldout") or {}).get("tests")
    assert page.locator("#study-heldout-panel").is_hidden()
    assert "herd_gap_curve" not in report  # a study without the curve shows no panel of it
    assert page.locator("#study-gap-curve-panel").is_hidden()


def check_figures(page: Any, report: dict[str, Any]) -> None:
    """Every PNG of the report is drawn inline (loaded, so the authorized fetch worked) as a
    figure captioned with its file name, in the order of the report's files."""
    pngs = [name for name in report["files"] if name.endswith(".png")]
    assert {"heatmaps.png", "learning_curves.png", "herd_gap.png"} <= set(pngs)
    loaded = (
        "n => [...document.querySelectorAll('#study-figures img')]"
        ".filter((i) => i.complete && i.naturalWidth > 0).length === n"
    )
    # the figures are fetched and drawn after the tables show; beside two trains: > 30 s
    page.wait_for_function(loaded, arg=len(pngs), timeout=120_000)
    drawn = page.eval_on_selector_all(
        "#study-figures figure",
        "fs => fs.map((f) => [f.dataset.file, f.querySelector('figcaption').textContent,"
        " f.querySelector('img').naturalWidth > 0])",
    )
    assert drawn == [[name, name, True] for name in pngs]


def check_download(page: Any, service: Service, study_id: int, name: str) -> None:
    with page.expect_download() as info:
        page.click(f"#study-files li[data-file='{name}'] a")
    saved = Path(info.value.path()).read_bytes()
    with service.client() as c:
        assert saved == c.get(f"/api/v1/studies/{study_id}/report/files/{name}").content
    assert info.value.suggested_filename == f"study-{study_id}-{name}"


@pytest.mark.slow  # about 85 s; CI runs it (-m "slow or not slow")
def test_cancel_and_a_late_answer_never_paints_the_next_study(
    page: Any, service: Service, smoke_study: int
) -> None:
    wait_finished(service, smoke_study)
    with service.client() as c:
        other = submit(c, smoke(name="cancelled-at-once"))["id"]
    open_dashboard(page, service)
    page.goto(f"{service.base}/#/studies/{other}")
    page.click("#study-cancel", timeout=10_000)  # shown while the study is queued or running
    with service.client() as c:
        s = wait_for(lambda: fully_reported(c, other), 60, "the second study to end")
        assert s["status"] == "cancelled" and s["cancel_requested"]
        assert c.get(f"/api/v1/studies/{other}/report").status_code == 404
    page.wait_for_selector("#study-status:text-is('cancelled')", timeout=10_000)
    assert page.locator("#study-cancel").is_hidden()

    held: list[Any] = []
    page.route(f"**/api/v1/studies/{smoke_study}/report", lambda route: held.append(route))
    page.goto(f"{service.base}/#/studies/{smoke_study}")
    for _ in range(50):  # Playwright's sync API runs the route handler while the page waits
        if held:
            break
        page.wait_for_timeout(200)
    assert held, "the first study's report was never asked for"
    page.goto(f"{service.base}/#/studies/{other}")
    page.wait_for_selector("#study-title:has-text('cancelled-at-once')")
    page.wait_for_selector("#study-steps tbody tr[data-step]")
    for route in held:
        route.continue_()
    page.wait_for_timeout(3000)  # the released answer arrives; the second study is refreshed
    assert "cancelled-at-once" in page.inner_text("#study-title")
    shown = cells(page, "evaluate")  # its steps all ended, no evaluation succeeded
    assert shown and all(cell["mean"] is None and not cell["pending"] for cell in shown)
    assert {cell["mark"] for cell in shown} == {"0/2 seeds: 2 failed or cancelled"}
    assert page.inner_text("#study-status") == "cancelled"
    assert page.locator("#study-heatmaps").count() == 0
    assert page.locator("#study-tests-panel").is_hidden()  # no report: no tests painted


GAP_CELLS_JS = """node => [...node.querySelectorAll('td[data-method]')].map((td) => ({
  env: td.closest('table').dataset.env, method: td.dataset.method, at: td.dataset.iteration,
  mean: td.dataset.mean ?? null, lower: td.dataset.lower ?? null, upper: td.dataset.upper ?? null,
  n: td.dataset.n ?? null, of: td.dataset.of ?? null,
  text: [...td.querySelectorAll('div')].map((d) => d.textContent),
}))"""


def gap_cells_shown(page: Any) -> dict[tuple[str, str, str], dict[str, Any]]:
    shown = page.eval_on_selector("#study-gap-curve", GAP_CELLS_JS)
    return {(c["env"], c["method"], c["at"]): c for c in shown}


def shows_curve(page: Any, curve: dict[str, Any]) -> bool:
    """Whether the panel has exactly the final curve's cells, with their means and n (the
    page polls: an earlier report's values may still be on it)."""
    want = {
        (row["env_id"], c, str(at)): row["cells"][c][str(at)]
        for row in curve["rows"]
        for at in row["iterations"]
        for c in curve["columns"]
    }
    got = gap_cells_shown(page)
    return got.keys() == want.keys() and all(
        (as_float(got[k]["mean"]), got[k]["n"]) == (v["mean"], str(v["n"])) for k, v in want.items()
    )


@pytest.mark.slow  # about a minute; CI runs it (-m "slow or not slow")
def test_the_study_page_shows_the_herd_gap_over_training(page: Any, service: Service) -> None:
    """A study with herd_gap_curve: per env a row per iteration, a column per method, each
    cell report.json's mean, interval and n; the definition, the last point's sentence and
    the not-measured notes as the report words them."""
    spec = smoke(
        methods=["rarl", "rolah"],
        evaluate=GAP_EVALUATE,
        cross_validation={"methods": []},
        herd_gap_curve={"iterations": [1, 2], "evaluate": {"worst_adversary_seeds": 1}},
    )
    with service.client() as c:
        study_id = int(submit(c, spec)["id"])
    _, report = wait_finished(service, study_id)
    curve = report["report"]["herd_gap_curve"]
    (row,) = curve["rows"]
    assert row["iterations"] == [1, 2, 3] and curve["columns"] == ["rarl", "rolah"]
    open_dashboard(page, service)
    page.goto(f"{service.base}/#/studies/{study_id}")
    page.wait_for_selector("#study-gap-curve-panel:not([hidden])", timeout=30_000)
    wait_for(partial(shows_curve, page, curve), 30, "the panel to show the final curve")
    got = gap_cells_shown(page)
    for at in row["iterations"]:
        for c in curve["columns"]:
            cell, td = row["cells"][c][str(at)], got[("Hopper-v5", c, str(at))]
            assert cell["n"] == 2 and td["n"] == "2" and td["of"] == cell["of"] == "normalized"
            assert (as_float(td["lower"]), as_float(td["upper"])) == (cell["lower"], cell["upper"])
            assert td["text"] == [
                f"{cell['mean']:.3f}",
                f"95 % CI [{cell['lower']:.3f}, {cell['upper']:.3f}]",
                f"n = 2, raw {cell['raw']['mean']:.1f}",
            ]
    note = page.inner_text("#study-gap-curve-note")
    assert curve["last_point"] in note and note.startswith(curve["definition"][0].upper())
    notes = page.eval_on_selector_all(
        "#study-gap-curve .gap-missing li", "lis => lis.map((li) => li.textContent)"
    )
    assert notes == row["missing_notes"]
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.locator("#study-gap-curve-panel").screenshot(path=str(SCREENSHOTS / "study-gap-curve.png"))
