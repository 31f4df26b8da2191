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
    md = promise_table.markdown({"tests/b.py::test_y": [9]}, results, when)
    row = next(line for line in md.splitlines() if line.startswith("| 9 |"))
    assert "1/1 passed" in row and "inputs = 12" in row
    assert "| 1 | At-least-once attempts, effects once | NONE |" in md
