"""The paper-settings study as its exports have it: the Study view benchmarks/paper_page.py
and benchmarks/paper_cost.py read, issue 16's targets, coverage and the page's number
formats."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.config import METHODS
from worker.rl.report import (
    load_results,
)
from worker.rl.study.local import StudyDir
from worker.rl.study.spec import StudySpec
from worker.rl.study.steps import Step, expand, topological_order

MAIN = "paper-table1"
TORSO = "paper-table1-torso"
STUDIES = (MAIN, TORSO)
TARGETS: dict[tuple[str, str], int] = {
    (MAIN, "Hopper-v5"): 3,
    (MAIN, "Walker2d-v5"): 2,
    (MAIN, "HalfCheetah-v5"): 2,
}
"""Issue 16's coverage targets: complete seeds per study and env."""
STOPPED = {
    TORSO: "stopped where it is: its finished results are a partial section, no target, no "
    "test; what it would still need is not planned",
}
"""Studies that go no further, and why (the torso row's target of 3 Hopper seeds is
withdrawn: at 5 N the protocol's worst-adversary test cannot see robustness)."""
WORST_CASE = Path(f"{MAIN}-worst-case") / "worst-case.json"
"""Each agent's worst case over every adversary tried against it (benchmarks/worst_case.py),
relative to the results dir; absent until it is computed."""
ABLATION = ("rolah-all", "rolah")
JOBS = 2
"""Steps run at once by the sitting that produced the exports, one core each."""
READING = f"{MAIN}-reading.md"
EARLIER = "reproduction-earlier.md"
NO_READING = "No reading yet: the results above are too few to read."
PROBE = Path(f"{MAIN}-probes") / "cost" / "results.json"
"""The cost probe's results (benchmarks/cost_probe.py), relative to the results dir."""


@dataclass
class Study:
    """One study as its export (or, before any export, its spec) has it."""

    name: str
    root: Path
    spec: StudySpec
    source: Path
    """study.json of the export, else the spec file."""
    steps: list[Step]
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    report: dict[str, Any] | None = None
    evals: list[dict[str, Any]] = field(default_factory=list)

    def env_steps(self, env: str, seed: int | None = None) -> list[Step]:
        return [s for s in self.steps if s.env_id == env and seed in (None, s.seed)]

    def done(self, steps: Iterable[Step]) -> list[Step]:
        return [s for s in steps if s.id in self.records]

    def measured(self, steps: Iterable[Step]) -> list[Step]:
        """The finished steps that measured something (a herd-gap point whose checkpoint
        was not kept finished without: worker/rl/study/local.py)."""
        return [s for s in self.done(steps) if self.records[s.id].get("measured", True)]

    def iteration_times(self, step: Step) -> list[float]:
        """A train step's per-iteration wall times from its run's metrics.jsonl (every
        sitting's; the record's wall_time_s counts the last sitting only)."""
        path = self.root / "runs" / step.env_id / step.run_name / "metrics.jsonl"
        lines = path.read_text().splitlines() if path.is_file() else []
        return [float(json.loads(ln)["wall_time_s"]) for ln in lines if ln.strip()]

    def wall_s(self, step: Step) -> float:
        """A finished step's wall time: a train step's iterations summed, else its record's."""
        times = self.iteration_times(step) if step.kind == "train" else []
        return float(sum(times)) if times else float(self.records[step.id]["wall_time_s"])


def load_study(root: Path, spec_file: Path) -> Study:
    """The export at `root`: its spec, plan, finished records, report and evaluations;
    without an export (no steps.json), the spec file's plan with nothing finished."""
    sd = StudyDir(root)
    if not sd.plan_path.is_file():
        spec = StudySpec.from_dict(json.loads(spec_file.read_text()))
        steps = topological_order(expand(spec))
        return Study(spec.name, root, spec, spec_file, steps)
    spec = StudySpec.from_dict(sd.spec_dict())
    steps = sd.load_steps()
    records = {s.id: r for s in steps if (r := sd.record(s)) is not None}
    study = Study(spec.name, root, spec, sd.spec_path, steps, records)
    report = sd.report_dir / "report.json"
    if records and report.is_file():
        study.report = json.loads(report.read_text())
    study.evals = [
        load_results(root / records[s.id]["results"])
        for s in steps
        if s.kind == "evaluate" and s.id in records
    ]
    return study


# -- small formatting helpers ----------------------------------------------------------


def rel_path(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def fmt_num(x: float) -> str:
    """1 decimal from 10 up, else 3 significant digits: 812.3, 5.43, 0.00843."""
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.3g}"


def fmt_mean_n(values: list[float], scale: float = 1.0) -> str:
    return f"{fmt_num(float(np.mean(values)) / scale)} (n={len(values)})" if values else "-"


def paper_cell(diff: float | None, test: dict[str, Any]) -> str:
    """The paper's difference `diff` beside a test of ours, and whether it lies inside our
    interval of the difference ("-" where the paper has none; no verdict where we did not
    test)."""
    if diff is None:
        return "-"
    if test["p"] is None:
        return f"{diff:+.2f}"
    inside = test["diff_lower"] <= diff <= test["diff_upper"]
    return f"{diff:+.2f} ({'inside' if inside else 'outside'})"


def md_table(head: list[str], rows: Iterable[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def method_order(methods: Iterable[str]) -> list[str]:
    return sorted(set(methods), key=lambda m: (METHODS.index(m) if m in METHODS else 99, m))


# -- coverage


@dataclass(frozen=True)
class Coverage:
    complete: list[int]
    in_progress: list[int]
    done: int
    total: int


def coverage_of(study: Study, env: str) -> Coverage:
    complete, partial = [], []
    for seed in study.spec.seeds:
        steps = study.env_steps(env, seed)
        finished = len(study.done(steps))
        if steps and finished == len(steps):
            complete.append(seed)
        elif finished:
            partial.append(seed)
    steps = study.env_steps(env)
    return Coverage(complete, partial, len(study.done(steps)), len(steps))


def study_env_pairs(studies: list[Study]) -> list[tuple[Study, str]]:
    by_name = {s.name: s for s in studies}
    pairs = [(s, env) for s in studies for env in s.spec.envs]
    for name, env in TARGETS:
        if name in by_name and env not in by_name[name].spec.envs:
            pairs.append((by_name[name], env))
    return pairs


# -- the paper's retention and the worst case --------------------------------------------


def paper_retention(env: str, row: str, method: str) -> float | None:
    """The paper's retention on a row: its Table 1's normalized return there over its
    undisturbed one (scale-free, so beside ours whatever its normalization); None where it
    has not both."""
    from benchmarks.reproduction_report import PAPER

    rows = PAPER.get(env, {})
    if row == "none" or method not in rows.get(row, {}) or method not in rows.get("none", {}):
        return None
    return rows[row][method][0] / rows["none"][method][0]


WorstCase = dict[tuple[str, str, int], dict[str, Any]]
"""worst-case.json's agents by (env, method, seed)."""


def load_worst_case(results: Path) -> WorstCase | None:
    """worst-case.json's agents by (env, method, seed); None where the file is absent."""
    path = results / WORST_CASE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    if data.get("format") != "rolah-worst-case" or data.get("version") != 1:
        raise ValueError(f"{path}: not a rolah-worst-case file of version 1")
    agents: WorstCase = {}
    for a in data["agents"]:
        agents[(str(a["env_id"]), str(a["method"]), int(a["seed"]))] = a
    return agents
