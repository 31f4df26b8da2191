"""docs/reproduction/worst-case.md and worst-case.json are what benchmarks/worst_case_page.py
makes of the committed worst-case files: a results commit without its regenerated page fails
here; and each agent's worst case is no weaker than any herd member tried against it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.worst_case_page import Data, build_page

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "reproduction" / "paper-table1-worst-case"
EXPORT = ROOT / "docs" / "reproduction" / "paper-table1"

pytestmark = [
    pytest.mark.no_database,  # files only: one pass
    pytest.mark.skipif(
        not (RESULTS / "restored.json").is_file(), reason="no worst-case results committed"
    ),
]


def test_the_committed_page_is_the_committed_results_page() -> None:
    text, doc = build_page(Data(EXPORT, RESULTS))
    assert text == (RESULTS.parent / "worst-case.md").read_text()
    assert doc == json.loads((RESULTS / "worst-case.json").read_text())


def test_every_worst_case_is_at_most_every_herd_member_tried() -> None:
    _, doc = build_page(Data(EXPORT, RESULTS))
    restored = json.loads((RESULTS / "restored.json").read_text())
    for case in (c for c in doc["agents"] if c["agent_status"] != "lost"):
        crosses = json.loads(
            (RESULTS / "crosses" / case["env_id"] / f"{case['run']}.json").read_text()
        )
        members = [r for h in crosses["herds"] for r in h["members"]]
        herds = [
            r
            for r in restored
            if r["env_id"] == case["env_id"]
            and r["status"] in ("verified", "replacement")
            and not r["run"].startswith("none-")
        ]
        assert len(crosses["herds"]) == len(herds)  # every restored herd was tried
        assert case["worst_return"] <= min(members)
        assert case["selected_retention"] == pytest.approx(
            case["worst_return"] / case["undisturbed"]
        )
        warm = (
            json.loads((RESULTS / "warm" / case["env_id"] / f"{case['run']}.json").read_text())
            if case["complete"]
            else None
        )
        if warm is not None:  # the held-out minimum counts the warm attackers' final scores
            final = min(warm["warm"]["seed_returns"]) / case["undisturbed"]
            assert case["retention"] <= final + 1e-12
