"""Write docs/promises.md: each promise of the service, the tests that check it, their last
outcome on each database backend and the figures they measured (faults injected, bad inputs
tried, load held).

    .venv/bin/python scripts/promise_table.py            # runs every promise test, both backends
    .venv/bin/python scripts/promise_table.py --report runs/promise-report.json \
        runs/promise-report-postgresql.json [MORE.json]

The tests carry `@pytest.mark.promise(n, ...)`; `pytest --promise-report FILE` (see
tests/conftest.py; scripts/test.sh passes it, one report per backend) records their
outcomes and figures, and the backend it ran on (`--backend`); each backend gets a column.
The load test's figures come from docs/promises/load.json (benchmarks/load_test.py --json),
the fault campaign's from docs/promises/fault-campaign.json (benchmarks/fault_campaign.py
--json), the suite's runs under a CPU burner from docs/promises/suite-under-load.json
(scripts/under_load.sh --record).
tests/unit/test_promise_table.py fails when a promise has no test or the table misses one.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "promises.md"
LOAD = ROOT / "docs" / "promises" / "load.json"
FAULTS = ROOT / "docs" / "promises" / "fault-campaign.json"
UNDER_LOAD = ROOT / "docs" / "promises" / "suite-under-load.json"
DEFAULT_REPORT = ROOT / "runs" / "promise-report.json"
PG_REPORT = ROOT / "runs" / "promise-report-postgresql.json"
BACKENDS = {"sqlite": "SQLite", "postgresql": "PostgreSQL"}
"""Column order and titles; a report without a `backend` is SQLite's (the suite's default)."""
Results = dict[str, dict[str, Any]]

PROMISES = {
    1: "At-least-once attempts, effects once",
    2: "A killed worker's job comes back",
    3: "Fencing: an expired lease can no longer write",
    4: "No duplicate metrics",
    5: "Bounded retries",
    6: "Cancel works",
    7: "Idempotent submission",
    8: 'No "database is locked"',
    9: "Checkpoints complete or absent",
    10: "Resume continues the run",
    11: "Safe loading",
    12: "Nothing open by default",
    13: "Downloads serve only registered files",
    14: "Bounded requests, quotas, retention",
}


def _marks(decorators: list[ast.expr]) -> list[int]:
    """The numbers of a `pytest.mark.promise(...)` decorator."""
    numbers: list[int] = []
    for d in decorators:
        if isinstance(d, ast.Call) and ast.unparse(d.func).endswith("mark.promise"):
            numbers += [int(ast.literal_eval(a)) for a in d.args]
    return numbers


def marked_tests(root: Path = ROOT) -> dict[str, list[int]]:
    """test id (file::name) -> promises, read from the test sources (no import, no run)."""
    found: dict[str, list[int]] = {}
    for path in sorted((root / "tests").rglob("test_*.py")):
        tree = ast.parse(path.read_text())
        rel = path.relative_to(root).as_posix()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                numbers = _marks(node.decorator_list)
                if numbers:
                    found[f"{rel}::{node.name}"] = sorted(set(numbers))
    return found


def run_promise_tests(report: Path, pg_report: Path) -> None:
    """Every promise test on SQLite; those with a database (integration, acceptance) again on
    PostgreSQL (a temp server the session starts: tests/conftest.py)."""
    base = [sys.executable, "-m", "pytest", "-q", "-m", "promise"]
    pg = ["--backend=postgresql", "tests/integration", "tests/acceptance"]
    for cmd in (
        [*base, f"--promise-report={report}"],
        [*base, f"--promise-report={pg_report}", *pg],
    ):
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, cwd=ROOT, check=False)


def by_backend(*reports: Path) -> dict[str, tuple[Results, str]]:
    """backend -> outcomes() of its reports, in BACKENDS' order."""
    grouped: dict[str, list[Path]] = {}
    for report in reports:
        backend = json.loads(report.read_text()).get("backend", "sqlite")
        grouped.setdefault(backend, []).append(report)
    order = [b for b in BACKENDS if b in grouped] + [b for b in grouped if b not in BACKENDS]
    return {b: outcomes(*grouped[b]) for b in order}


def outcomes(*reports: Path) -> tuple[Results, str]:
    """Per test id (file::function, parameters merged): outcome, duration, figures.
    Of several reports, a later one's entry for a test case replaces an earlier one's."""
    entries: dict[str, dict[str, Any]] = {}
    finished = []
    for report in reports:
        data = json.loads(report.read_text())
        entries |= {e["nodeid"]: e for e in data["tests"]}
        finished.append(data.get("finished_at", "?"))
    merged: dict[str, dict[str, Any]] = {}
    for entry in entries.values():
        file, _, name = entry["nodeid"].partition("::")
        key = f"{file}::{name.split('[')[0]}"
        m = merged.setdefault(key, {"outcome": "passed", "duration_s": 0.0, "figures": {}, "n": 0})
        m["n"] += 1
        m["duration_s"] += entry["duration_s"]
        if entry["outcome"] != "passed":
            m["outcome"] = entry["outcome"]
        for k, v in entry["figures"].items():
            label = k if "[" not in entry["nodeid"] else f"{k} [{entry['nodeid'].split('[')[1]}"
            m["figures"][label] = v
    return merged, ", ".join(finished)


def _test_label(test_id: str, result: dict[str, Any] | None) -> str:
    label = f"`{test_id.split('::')[1]}` ({test_id.split('/')[1]})"
    return label + (f", {result['n']} cases" if result and result["n"] > 1 else "")


def _figures_text(figures: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in figures.items()) or "-"


def _stored(path: Path) -> Any:
    """The figures a benchmark stored in `path` (JSON), or None before its first run."""
    return json.loads(path.read_text()) if path.exists() else None


def _missing(command: str, path: Path) -> list[str]:
    return [f"(none stored yet: `{command} {path.relative_to(ROOT)}`)"]


def _load_lines() -> list[str]:
    if (f := _stored(LOAD)) is None:
        return _missing("benchmarks/load_test.py --json", LOAD)
    lines = [
        f"Measured {f['measured_at']} on {f['cpu_count']} cores: {f['duration_s']:.0f} s, "
        f"{f['clients']} API clients submitting and polling, {f['workers']} worker processes "
        f"claiming, heartbeating, writing metrics and finishing; "
        f"{f['jobs_finished']} jobs through the queue, "
        f"{sum(h['n'] for h in f['http'].values())} HTTP requests, "
        f'**{f["http_5xx"]} 5xx, {f["database_locked_errors"]} "database is locked"**.',
        "",
        "| operation | n | per s | p50 ms | p99 ms |",
        "|---|---|---|---|---|",
    ]
    for op, h in f["http"].items():
        lines.append(
            f"| {op} | {h['n']} | {h['per_s']:.1f} | {h['p50_ms']:.1f} | {h['p99_ms']:.1f} |"
        )
    ops = ", ".join(f"{k} {v}" for k, v in f["worker_ops"].items())
    lines += ["", f"Worker writes: {ops} ({f['worker_ops_per_s']:.0f} per s)."]
    return lines


def _fault_lines() -> list[str]:
    if (f := _stored(FAULTS)) is None:
        return _missing("benchmarks/fault_campaign.py --json", FAULTS)
    lines = [
        f"Measured {f['measured_at']} on {f['cpu_count']} cores: `{f['command']}`. Real",
        "`rolah worker` processes, each stopped at a chosen moment of a job (its test hook,",
        "worker/test_pause.py) by SIGTERM or SIGKILL; on PostgreSQL some trials restart the",
        "server at that moment first. Lease 3 s; stop grace 5 s; goal 0 in every column from",
        "*failed* to *fatal errors*. *Back in queue*: from the stop to the job queued again",
        "(given back, or its lease reaped); *running again*: to its next attempt's start (one",
        "worker at a time: the next one starts up and may run an older job first).",
        "",
        "| backend | stops | PG restarts | jobs | failed | lost | run after success "
        "| redone past a checkpoint | studies failed | crashes for a SIGTERM | fatal errors "
        "| back in queue, median / max | running again, median / max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for b in f["backends"]:
        lines.append(_fault_row(b))
    for title, key in (("Moments", "moments"), ("Jobs held at the stop", "job_kinds_hit")):
        counts: dict[str, int] = {}
        for b in f["backends"]:
            for m, n in b[key].items():
                counts[m] = counts.get(m, 0) + n
        lines += ["", f"{title} (trials, both backends): "]
        lines[-1] += ", ".join(f"{m} {n}" for m, n in sorted(counts.items())) + "."
    return lines


def _fault_row(b: dict[str, Any]) -> str:
    def spread(d: dict[str, Any]) -> str:
        return "; ".join(
            f"{sig} {v['median']:.1f} / {v['max']:.1f} s" for sig, v in d.items() if v["n"]
        )

    stops = ", ".join(f"{n} {sig}" for sig, n in sorted(b["stops"].items()))
    cells = [
        BACKENDS.get(b["backend"], b["backend"]),
        f"{b['trials']} ({stops})",
        str(b["postgresql_restarts"]),
        f"{b['jobs']} ({b['jobs_succeeded']} succeeded)",
        str(len(b["jobs_failed"])),
        str(len(b["jobs_lost"])),
        str(len(b["jobs_run_after_success"])),
        str(len(b["iterations_redone_past_a_checkpoint"])),
        f"{len(b['studies_failed'])} of {b['studies']}",
        str(len(b["crashes_counted_for_a_sigterm"])),
        str(b["fatal_errors"]),
        spread(b["requeue_s"]),
        spread(b["resume_s"]),
    ]
    return "| " + " | ".join(cells) + " |"


def _under_load_lines() -> list[str]:
    if (runs := _stored(UNDER_LOAD)) is None:
        return [
            f"(none stored yet: `bash scripts/under_load.sh --record "
            f"{UNDER_LOAD.relative_to(ROOT)} bash .ci/run`)"
        ]
    lines = [
        f"`bash scripts/under_load.sh --record {UNDER_LOAD.relative_to(ROOT)} bash .ci/run`: the",
        "whole suite (both backends, long tests included) while one busy loop per core runs.",
        "",
        "| started | command | burners / cores | minutes | exit status |",
        "|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['started']} | `{r['command']}` | {r['burners']} / {r['cores']} "
            f"| {r['seconds'] / 60:.0f} | {r['exit_status']} |"
        )
    return lines


def _outcome_cell(ids: list[str], results: Results) -> str:
    """'3/4 passed, 1 skipped, 2 not run' over the tests `ids` in one backend's results."""
    ran = [results[t] for t in ids if t in results]
    passed = sum(o["outcome"] == "passed" for o in ran)
    skipped = sum(o["outcome"] == "skipped" for o in ran)
    text = f"{passed}/{len(ids)} passed"
    text += f", {skipped} skipped" if skipped else ""
    return text + (f", {len(ids) - len(ran)} not run" if len(ran) < len(ids) else "")


def _figures_cell(ids: list[str], runs: dict[str, tuple[Results, str]]) -> str:
    lines = []
    for backend, (results, _) in runs.items():
        prefix = f"*{BACKENDS.get(backend, backend)}*: " if len(runs) > 1 else ""
        lines += [
            prefix + _figures_text(results[t]["figures"])
            for t in ids
            if t in results and results[t]["figures"]
        ]
    return "<br>".join(lines) or "-"


def markdown(tests: dict[str, list[int]], runs: dict[str, tuple[Results, str]]) -> str:
    """The page: per promise its tests, an outcome column per backend, the figures."""
    names = [BACKENDS.get(b, b) for b in runs]
    when = "; ".join(f"{BACKENDS.get(b, b)} {w}" for b, (_, w) in runs.items())
    first = next(iter(runs.values()), ({}, ""))[0]
    parts = [
        "# The promises and their tests",
        "",
        "Generated by `scripts/promise_table.py` from the test sources (`@pytest.mark.promise`)",
        f"and the last promise-test reports ({when}); do not edit by hand. The promises are",
        "the service's guarantees; each row lists every test that checks it, with its last",
        "outcome on each database backend (`scripts/test.sh` runs the suite on SQLite, then the",
        "integration and acceptance tests that touch a database on PostgreSQL; a test about",
        "one backend is skipped",
        "on the other, a unit test touches no database and is not run there) and the figures",
        "it measured.",
        "",
        f"| # | promise | tests | {' | '.join(names)} | figures |",
        "|---|---|---|" + "---|" * len(names) + "---|",
    ]
    for n, title in PROMISES.items():
        ids = [t for t, ns in tests.items() if n in ns]
        labels = "<br>".join(_test_label(t, first.get(t)) for t in ids) or "NONE"
        cells = " | ".join(_outcome_cell(ids, results) for results, _ in runs.values())
        parts.append(f"| {n} | {title} | {labels} | {cells} | {_figures_cell(ids, runs)} |")
    parts += ["", "## Load held (benchmarks/load_test.py)", "", *_load_lines(), ""]
    parts += ["## Stops and faults (benchmarks/fault_campaign.py)", "", *_fault_lines(), ""]
    parts += ["## The suite under load (scripts/under_load.sh)", "", *_under_load_lines(), ""]
    return "\n".join([*parts, *_every_test(tests, runs)]) + "\n"


def _every_test(tests: dict[str, list[int]], runs: dict[str, tuple[Results, str]]) -> list[str]:
    names = [BACKENDS.get(b, b) for b in runs]
    lines = ["## Every promise test", "", f"| test | promises | {' | '.join(names)} | seconds |"]
    lines.append("|---|---|" + "---|" * len(names) + "---|")
    for t, ns in sorted(tests.items()):
        found = [results.get(t) for results, _ in runs.values()]
        states = " | ".join(o["outcome"] if o else "not run" for o in found)
        seconds = " / ".join(f"{o['duration_s']:.1f}" if o else "-" for o in found)
        lines.append(f"| `{t}` | {', '.join(map(str, ns))} | {states} | {seconds} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--report", nargs="+", default=None, help="use these promise reports instead of running"
    )
    p.add_argument("--out", default=str(DOC))
    args = p.parse_args(argv)
    if args.report is None:
        run_promise_tests(DEFAULT_REPORT, PG_REPORT)
    reports = [Path(r) for r in args.report] if args.report else [DEFAULT_REPORT, PG_REPORT]
    for report in reports:
        if not report.exists():
            p.error(f"--report: no such file: {report}")
    runs = by_backend(*reports)
    tests = marked_tests()
    Path(args.out).write_text(markdown(tests, runs))
    missing = [n for n in PROMISES if not any(n in ns for ns in tests.values())]
    failed = [
        f"{t} ({backend})"
        for backend, (results, _) in runs.items()
        for t, o in results.items()
        if o["outcome"] == "failed"
    ]
    print(
        f"wrote {args.out}: {len(tests)} promise tests, backends {', '.join(runs)}; "
        f"no test for {missing or 'none'}; failed: {failed or 'none'}"
    )
    return 1 if missing or failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
