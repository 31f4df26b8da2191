"""The promise table (docs/promises.md) covers every promise and every promise test."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import promise_table  # noqa: E402


def test_every_promise_has_a_test():
    tests = promise_table.marked_tests()
    for n in promise_table.PROMISES:
        assert any(n in ns for ns in tests.values()), f"promise {n} has no test"


def test_the_table_in_the_docs_lists_every_promise_test():
    """Adding a promise test without regenerating docs/promises.md fails here."""
    doc = (ROOT / "docs" / "promises.md").read_text()
    missing = [t for t in promise_table.marked_tests() if f"`{t}`" not in doc]
    assert not missing, f"run scripts/promise_table.py; docs/promises.md lacks {missing}"


def test_a_failed_parameter_fails_its_test_and_figures_are_kept(tmp_path):
    report = tmp_path / "r.json"
    entries = [
        ("tests/a.py::test_x[one]", "passed", {"kills": 3}),
        ("tests/a.py::test_x[two]", "failed", {}),
        ("tests/b.py::test_y", "passed", {"inputs": 12}),
    ]
    tests = [
        {"nodeid": i, "promises": [9], "outcome": o, "duration_s": 1.5, "figures": f}
        for i, o, f in entries
    ]
    report.write_text(json.dumps({"tests": tests, "finished_at": "now"}))
    results, when = promise_table.outcomes(report)
    assert when == "now"
    assert results["tests/a.py::test_x"]["outcome"] == "failed"
    assert results["tests/a.py::test_x"]["n"] == 2
    assert results["tests/a.py::test_x"]["figures"] == {"kills [one]": 3}
    assert results["tests/b.py::test_y"] == {
        "outcome": "passed",
        "duration_s": 1.5,
        "figures": {"inputs": 12},
        "n": 1,
    }
    md = promise_table.markdown({"tests/b.py::test_y": [9]}, {"sqlite": (results, when)})
    row = next(line for line in md.splitlines() if line.startswith("| 9 |"))
    assert "1/1 passed" in row and "inputs = 12" in row
    assert "| 1 | At-least-once attempts, effects once | NONE |" in md


def _report(path: Path, backend: str | None, entries: list[tuple[str, str, dict]]) -> Path:
    tests = [
        {"nodeid": i, "promises": [9], "outcome": o, "duration_s": 2.0, "figures": f}
        for i, o, f in entries
    ]
    data = {"tests": tests, "finished_at": f"at-{backend}"}
    path.write_text(json.dumps(data | ({"backend": backend} if backend else {})))
    return path


def test_each_backend_gets_its_own_column(tmp_path):
    """A report per backend: the SQLite and the PostgreSQL outcome side by side; a test one
    backend skipped or never ran says so there; a failure on either fails the page's run."""
    sqlite = _report(
        tmp_path / "s.json",
        None,  # no backend: an older report, SQLite's
        [("tests/a.py::test_x", "passed", {"kills": 3}), ("tests/u.py::test_u", "passed", {})],
    )
    pg = _report(
        tmp_path / "p.json",
        "postgresql",
        [("tests/a.py::test_x", "failed", {"kills": 4}), ("tests/b.py::test_s", "skipped", {})],
    )
    runs = promise_table.by_backend(pg, sqlite)
    assert list(runs) == ["sqlite", "postgresql"]  # columns in a fixed order
    tests = {"tests/a.py::test_x": [9], "tests/b.py::test_s": [9], "tests/u.py::test_u": [9]}
    md = promise_table.markdown(tests, runs)
    assert "| # | promise | tests | SQLite | PostgreSQL | figures |" in md
    row = next(line for line in md.splitlines() if line.startswith("| 9 |"))
    cells = [c.strip() for c in row.split("|")]
    assert cells[4] == "2/3 passed, 1 not run"
    assert cells[5] == "0/3 passed, 1 skipped, 1 not run"
    assert "*SQLite*: kills = 3" in cells[6] and "*PostgreSQL*: kills = 4" in cells[6]
    assert "| `tests/a.py::test_x` | 9 | passed | failed | 2.0 / 2.0 |" in md
    assert "| `tests/u.py::test_u` | 9 | passed | not run | 2.0 / - |" in md
    assert "SQLite at-None; PostgreSQL at-postgresql" in md
    out = tmp_path / "page.md"
    assert promise_table.main(["--report", str(sqlite), str(pg), "--out", str(out)]) == 1
    assert out.read_text().count("| SQLite | PostgreSQL |") == 2
