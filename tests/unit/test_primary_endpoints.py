"""The primary endpoints a study spec declares (report.primary, worker/rl/study/spec.py):
validated, round-tripped, and never part of what a step computes (its digest)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from worker.rl.study.spec import StudyError, StudySpec
from worker.rl.study.steps import expand

ROOT = Path(__file__).resolve().parents[2]
PAPER = ("paper-table1", "paper-table1-torso")


def _spec(name: str) -> dict[str, Any]:
    return dict(json.loads((ROOT / "studies" / f"{name}.json").read_text()))


@pytest.mark.parametrize("name", PAPER)
def test_the_paper_studies_declare_retention_against_the_worst_case(name: str) -> None:
    spec = StudySpec.from_dict(_spec(name))
    assert spec.primary is not None
    p = spec.primary
    assert (p.measure, p.against, p.reference) == ("retention", "worst_case", "rolah")
    assert p.methods == ("none", "rarl", "rap", "rolah-all")
    assert p.envs == spec.envs and p.correction == "holm-study" and p.alpha == 0.05
    assert len(p.family()) == 4 * len(spec.envs)


@pytest.mark.parametrize("name", PAPER)
def test_declaring_them_changes_no_step_digest_of_the_committed_exports(name: str) -> None:
    """The committed plan (steps.json) was expanded before the declaration: every step's
    id and digest is the same with it, so no finished result is invalidated."""
    plan = json.loads((ROOT / "docs" / "reproduction" / name / "steps.json").read_text())
    committed = {s["id"]: s["digest"] for s in plan["steps"]}
    now = {s.id: s.digest for s in expand(StudySpec.from_dict(_spec(name)))}
    assert now == committed
    without = _spec(name)
    del without["report"]["primary"]
    assert {s.id: s.digest for s in expand(StudySpec.from_dict(without))} == committed


def test_the_declaration_round_trips_and_is_absent_when_not_declared() -> None:
    spec = StudySpec.from_dict(_spec("paper-table1"))
    again = StudySpec.from_dict(spec.to_dict())
    assert again.primary == spec.primary
    assert again.to_dict()["report"]["primary"]["methods"] == ["none", "rarl", "rap", "rolah-all"]
    bare = _spec("paper-table1")
    del bare["report"]["primary"]
    plain = StudySpec.from_dict(bare)
    assert plain.primary is None and plain.to_dict()["report"] == {"interval": "student-t"}


def test_defaults_take_every_other_method_and_env() -> None:
    data = _spec("paper-table1")
    data["report"]["primary"] = {}
    p = StudySpec.from_dict(data).primary
    assert p is not None
    assert p.methods == ("none", "rarl", "rap", "rolah-all") and p.against == "worst_case"
    assert p.family()[:2] == [("Hopper-v5", "none"), ("Hopper-v5", "rarl")]


@pytest.mark.parametrize(
    ("primary", "path"),
    [
        ({"measure": "return"}, "report.primary.measure"),
        ({"against": "grid"}, "report.primary.against"),
        ({"correction": "bonferroni"}, "report.primary.correction"),
        ({"reference": "ppo"}, "report.primary.reference"),
        ({"methods": ["rolah"]}, "report.primary.methods[0]"),
        ({"methods": []}, "report.primary.methods"),
        ({"envs": ["Ant-v5"]}, "report.primary.envs[0]"),
        ({"alpha": 1.5}, "report.primary.alpha"),
        ({"tests": 3}, "report.primary.tests"),
        ("retention", "report.primary"),
    ],
)
def test_a_bad_declaration_names_its_field(primary: Any, path: str) -> None:
    data = copy.deepcopy(_spec("paper-table1"))
    data["report"]["primary"] = primary
    with pytest.raises(StudyError) as err:
        StudySpec.from_dict(data)
    assert err.value.path == path
