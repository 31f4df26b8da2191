"""docs/reproduction.md: the page of the paper-settings study (issue 16), from its exports.

    python benchmarks/reproduce.py report

Every number of ours comes from the committed exports docs/reproduction/paper-table1/ and
docs/reproduction/paper-table1-torso/ (`rolah study export`: study.json, steps.json, the
step records steps/<id>.json, the evaluations' results.json) and from their
report/report.json (`rolah study report`, which `reproduce.py report` regenerates
first); the paper's numbers come from benchmarks/reproduction_report.PAPER. A study
not exported yet is read from its spec (studies/NAME.json) for its protocol and plan only.
The page has no timestamp and a fixed order: regenerating it from the same files gives
the same bytes. The hand-written reading, docs/reproduction/paper-table1-reading.md, is
included verbatim where it exists.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.reproduction_report import (
    PAPER,
    TABLE1_METHODS,
    fmt,
    fmt_paper,
)
from worker.rl.config import METHODS, TrainConfig
from worker.rl.power import MAX_SEEDS, POWER, detectable_difference, seeds_needed
from worker.rl.report import (
    DIAGNOSTICS_DEFINITION,
    METHOD_LABELS,
    column_label,
    herd_diagnostics_markdown,
    herd_gap_markdown,
    load_results,
)
from worker.rl.run_dir import latest_checkpoint_file
from worker.rl.stats import fmt_p
from worker.rl.study.local import StudyDir, replacements_markdown
from worker.rl.study.spec import StudySpec
from worker.rl.study.steps import Step, expand, topological_order

MAIN = "paper-table1"
TORSO = "paper-table1-torso"
STUDIES = (MAIN, TORSO)
TARGETS: dict[tuple[str, str], int] = {
    (MAIN, "Hopper-v5"): 3,
    (MAIN, "Walker2d-v5"): 2,
    (MAIN, "HalfCheetah-v5"): 2,
    (TORSO, "Hopper-v5"): 3,
}
"""Issue 16's coverage targets: complete seeds per study and env (the torso row on Hopper
is held to Hopper's 3 seeds)."""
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


def _rel(path: Path, start: Path) -> str:
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def _num(x: float) -> str:
    """1 decimal from 10 up, else 3 significant digits: 812.3, 5.43, 0.00843."""
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.3g}"


def _mean_n(values: list[float], scale: float = 1.0) -> str:
    return f"{_num(float(np.mean(values)) / scale)} (n={len(values)})" if values else "-"


def _table(head: list[str], rows: Iterable[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def _method_order(methods: Iterable[str]) -> list[str]:
    return sorted(set(methods), key=lambda m: (METHODS.index(m) if m in METHODS else 99, m))


# -- 1. the header -----------------------------------------------------------------------


def header(studies: list[Study], base: Path, doc: Path) -> list[str]:
    dirs = " and ".join(f"{_rel(s.root, base)}/" for s in studies)
    earlier = _rel(doc.parent / EARLIER, doc.parent)
    return [
        "# Reproducing the paper's claims: the paper's settings",
        "",
        f"Generated by `python benchmarks/reproduce.py report` from {dirs} (the committed "
        "exports of the studies, `rolah study export`); do not edit by hand. The earlier, "
        f"smaller protocol's results are on [docs/{EARLIER}]({earlier}), separately "
        "labelled: another protocol, not comparable with this page's numbers.",
        "",
    ]


# -- 2. the protocol ---------------------------------------------------------------------


def _config(spec: StudySpec, env: str) -> TrainConfig:
    """The train config of the study's first run on `env` (the protocol's, method aside)."""
    return spec.train_config(env, spec.methods[0], spec.seeds[0])


def _bodies(spec: StudySpec) -> str:
    parts = []
    for env in spec.envs:
        parts.append(f"{env}: {', '.join(_config(spec, env).bodies)}")
    return "; ".join(parts)


def _ours(spec: StudySpec) -> dict[str, str]:
    t = _config(spec, spec.envs[0])
    e, c = spec.evaluate_values(), spec.cross_values()
    return {
        "herd m, worst-k": f"{t.herd_size}, {t.worst_k}",
        "networks": ", ".join(map(str, t.hidden_sizes)),
        "optimizer": t.optimizer,
        "agent batch (env steps per iteration)": str(t.batch_size),
        "adversary batch (steps per adversary)": str(t.adversary_batch_size),
        "gamma": f"{t.gamma:g}",
        "GAE lambda": f"{t.gae_lambda:g}",
        "TRPO KL bound": f"{t.max_kl:g}",
        "iterations": str(t.iterations),
        "seeds": f"{len(spec.seeds)} ({', '.join(map(str, spec.seeds))})",
        "adversary preset and bodies": f"{t.adversary} ({_bodies(spec)})",
        "force bound per axis": f"{t.force_bound:g} N",
        "evaluation grid": str(e["grid"]),
        "episodes per cell (and per test)": str(e["episodes"]),
        "action noise std": f"{e['noise']:g}",
        "worst adversary (seeds x iterations x batch)": f"{e['worst_adversary_seeds']} x "
        f"{e['worst_adversary_iterations']} x {e['worst_adversary_batch_size']}",
        "cross-validation": f"herds of {', '.join(spec.cross_validation.methods)}, "
        f"{c['episodes']} episodes; with self: {'yes' if spec.cross_validation.self_ else 'no'}",
    }


PAPER_PROTOCOL = {
    "herd m, worst-k": "10, 3",
    "networks": "256, 256, 256",
    "optimizer": "trpo",
    "agent batch (env steps per iteration)": "4000",
    "adversary batch (steps per adversary)": "4000 (rllab's batch; the paper gives one batch size)",
    "gamma": "0.995",
    "GAE lambda": "0.97",
    "TRPO KL bound": "0.01",
    "iterations": "500",
    "seeds": "10",
    "adversary preset and bodies": "RARL's bodies; Table 1's second Hopper row: the torso",
    "force bound per axis": "RARL's (not stated in the paper)",
    "evaluation grid": "11 x 11 over mass and friction (ranges not stated)",
    "episodes per cell (and per test)": "not stated",
    "action noise std": "not stated",
    "worst adversary (seeds x iterations x batch)": "10 seeds (iterations, batch not stated)",
    "cross-validation": "each method against the others' herds and its own (the appendix)",
}
"""The paper's column of the protocol table (its appendix, as the spec's description
cites it); ours is read from study.json."""


def _spec_diff(main: StudySpec, other: StudySpec) -> list[str]:
    """What `other` sets otherwise than `main` (its value), the name and description aside."""
    a, b = main.to_dict(), other.to_dict()
    keys = ("envs", "methods", "seeds", "evaluate", "cross_validation", "report")
    diff = [f"{k} = {json.dumps(b.get(k))}" for k in keys if a.get(k) != b.get(k)]
    train = sorted(set(a["train"]) | set(b["train"]))
    changed = [k for k in train if a["train"].get(k) != b["train"].get(k)]
    return diff + [f"train.{k} = {json.dumps(b['train'].get(k))}" for k in changed]


def _source(study: Study, base: Path) -> str:
    where = _rel(study.source, base)
    if study.source.name == "study.json":
        return f"{where} ({study.name})"
    return f"{where} ({study.name}: no export yet, its spec)"


def protocol(main: Study, torso: Study, base: Path) -> list[str]:
    ours = _ours(main.spec)
    rows = [[k, ours[k], PAPER_PROTOCOL[k]] for k in ours]
    diff = _spec_diff(main.spec, torso.spec)
    return [
        "## Protocol",
        "",
        f"Ours: {_source(main, base)}. Each run trains for the iterations "
        "below; every evaluation is of its final checkpoint.",
        "",
        *_table(["", "ours", "the paper"], rows),
        "",
        f"The torso row, {_source(torso, base)}, is the same protocol but for "
        f"{'; '.join(diff) if diff else 'nothing'}: adversary preset and bodies "
        f"{_ours(torso.spec)['adversary preset and bodies']}.",
        "",
    ]


# -- 3. the normalization ----------------------------------------------------------------


def normalization(studies: list[Study]) -> list[str]:
    stated = [f"{s.name}: {s.report['normalization']}" for s in studies if s.report]
    setting = studies[0].spec.evaluate_values()["normalization"]
    ours = "; ".join(stated) if stated else f"no report yet; the spec's: {setting}"
    return [
        "## Normalization",
        "",
        "The paper never defines its normalized return. Ours is the one the report's "
        f"`normalization` field states ({ours}): the mean return over a test's episodes "
        "divided by D4RL's expert reference return of the env (docs/evaluation.md). So our "
        "absolute numbers and the "
        "paper's are not on a known common scale: compare orderings and differences, not "
        "levels.",
        "",
    ]


# -- 4. coverage ---------------------------------------------------------------------------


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


def _seeds(seeds: list[int]) -> str:
    return f"{', '.join(map(str, seeds))} ({len(seeds)})" if seeds else "none"


def _pairs(studies: list[Study]) -> list[tuple[Study, str]]:
    by_name = {s.name: s for s in studies}
    pairs = [(s, env) for s in studies for env in s.spec.envs]
    for name, env in TARGETS:
        if name in by_name and env not in by_name[name].spec.envs:
            pairs.append((by_name[name], env))
    return pairs


def _per_seed(study: Study) -> str:
    steps = study.env_steps(study.spec.envs[0], study.spec.seeds[0])
    kinds = {"train": "trains", "evaluate": "evaluations", "cross": "cross-validations"}
    counts = ", ".join(f"{sum(s.kind == k for s in steps)} {v}" for k, v in kinds.items())
    return f"{study.name}: {len(steps)} steps per env and seed, {counts}"


def coverage(studies: list[Study]) -> list[str]:
    rows = []
    for study, env in _pairs(studies):
        c = coverage_of(study, env)
        target = TARGETS.get((study.name, env))
        status = "-" if target is None else ("met" if len(c.complete) >= target else "not yet")
        goal = "-" if target is None else f">= {target} complete seeds"
        if env not in study.spec.envs:
            goal += " (not in the study's plan)"
        row = [study.name, env, _seeds(c.complete), _seeds(c.in_progress)]
        rows.append(row + [f"{c.done}/{c.total}", goal, status])
    head = ["study", "env", "seeds complete", "seeds in progress", "steps done", "target"]
    lines = ["## Coverage", ""]
    if not any(s.records for s in studies):
        lines += ["Nothing finished yet: no step of either study is in the exports.", ""]
    lines += [
        "A seed of an env is complete when every step of that env and seed has finished "
        f"({_per_seed(studies[0])}), in progress when some have. The targets are issue 16's "
        "(the torso row on Hopper held to Hopper's 3 seeds).",
        "",
        *_table([*head, "status"], rows),
        "",
    ]
    return lines


# -- 5. cost -------------------------------------------------------------------------------


def _walls(study: Study, env: str, method: str, kind: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == kind]
    return [study.wall_s(s) for s in study.done(steps)]


def _median_iteration(study: Study, env: str, method: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == "train"]
    return [float(np.median(t)) for s in study.done(steps) if (t := study.iteration_times(s))]


def _train_field(study: Study, env: str, method: str, key: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == "train"]
    values = [study.records[s.id].get(key) for s in study.done(steps)]
    return [float(v) for v in values if v is not None]


def cost_row(study: Study, env: str, method: str) -> list[str] | None:
    walls = {k: _walls(study, env, method, k) for k in ("train", "evaluate", "cross")}
    if not any(walls.values()):
        return None
    env_steps = _train_field(study, env, method, "env_steps")
    agent_steps = _train_field(study, env, method, "agent_steps")
    return [
        study.name,
        env,
        METHOD_LABELS.get(method, method),
        _mean_n(walls["train"], 60),
        _mean_n(_median_iteration(study, env, method)),
        _mean_n(env_steps, 1e6),
        _mean_n(agent_steps, 1e6),
        _mean_n(walls["evaluate"], 60),
        _mean_n(walls["cross"], 60),
    ]


def seed_cost_s(study: Study, env: str) -> tuple[float, int] | None:
    """The mean over complete seeds of the sum of their steps' wall times (core-seconds:
    each step ran on one core), and how many seeds; None before a seed is complete."""
    sums = [
        sum(study.wall_s(s) for s in study.env_steps(env, seed))
        for seed in coverage_of(study, env).complete
    ]
    return (float(np.mean(sums)), len(sums)) if sums else None


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _hours(seconds: float) -> str:
    return f"{_num(seconds / 3600)} core-hours"


def load_probe(results: Path) -> dict[str, Any] | None:
    path = results / PROBE
    return json.loads(path.read_text()) if path.is_file() else None


def probe_text(study: Study, env: str, probe: dict[str, Any] | None) -> str:
    """The probe's train-iteration ratios of `env` to Hopper, method by method, times the
    study's measured mean Hopper train of each method: `env`'s five trains per seed.
    "" without a probe of `env`, or before every method has a finished Hopper train."""
    ratios = (probe or {}).get("ratio_to_reference", {}).get(env)
    if probe is None or not ratios or env == probe["reference_env"]:
        return ""
    methods = _method_order(study.spec.methods)
    walls = {m: _walls(study, "Hopper-v5", m, "train") for m in methods}
    if any(m not in ratios or not walls[m] for m in methods):
        return ""
    hopper = sum(float(np.mean(walls[m])) for m in methods)
    scaled = sum(float(np.mean(walls[m])) * ratios[m] for m in methods)
    each = ", ".join(f"{METHOD_LABELS.get(m, m)} {ratios[m]:.2f}" for m in methods)
    return (
        f" A probe ({PROBE.parent.as_posix()}/, benchmarks/cost_probe.py, "
        f"{probe['iterations']} iterations per train, every env in one run) measured this "
        f"env's train iterations at {each} times Hopper's. Scaled by them, the mean Hopper "
        f"trains ({_hours(hopper)} per seed) become about {_hours(scaled)} per seed of "
        "trains here; the evaluations are not probed. A guide, not a measurement: the "
        "probe times a train's first iterations, and an iteration's time moves as the "
        "agent's episodes lengthen over a train."
    )


def _missing_line(
    study: Study, env: str, hopper: tuple[float, int] | None, probe: dict[str, Any] | None
) -> str:
    """One complete seed's measured cost and what the missing seeds of the target would
    cost; without a complete seed, Hopper's per-seed cost as the only measured figure, and
    the cost probe's scaling of Hopper's trains where there is one."""
    target = TARGETS.get((study.name, env), 0)
    missing = max(0, target - len(coverage_of(study, env).complete))
    measured = seed_cost_s(study, env)
    head = f"- {study.name}, {env}: "
    if measured is None:
        head += f"no complete seed yet, so no measured per-seed cost ({missing} missing)"
        if hopper is None:
            return head + "."
        return head + (
            f"; the only measured figure is {MAIN} Hopper-v5's {_hours(hopper[0])} per seed "
            "(another env's: a guide, not a measurement of this one)."
            + (probe_text(study, env, probe) if study.name == MAIN else "")
        )
    each, n = measured
    head += f"one complete seed cost {_hours(each)} (mean over {_count(n, 'complete seed')})"
    return head + ("; the target is met." if not missing else f"; {missing} missing.")


# -- 5b. what the targets still need ---------------------------------------------------------


KIND_NOUNS = {"train": "train", "evaluate": "evaluation", "cross": "cross-validation"}


@dataclass
class Remaining:
    """The pending steps of a target's seeds and their estimated core-seconds."""

    seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KIND_NOUNS, 0))
    part_trained: dict[str, int] = field(default_factory=lambda: {"train": 0, "replacement": 0})
    """Runs with a carried checkpoint short of their last iteration, trains and replacements."""
    replacements: int = 0
    from_hopper: int = 0
    """Steps estimated from the main study's Hopper figures (trains scaled by the probe)."""
    unknown: int = 0
    """Steps with nothing measured to estimate them from (left out of `seconds`)."""


def target_seeds(study: Study, env: str) -> list[int]:
    """The seeds that would meet the target soonest: most steps done first, then lowest."""
    done = {seed: len(study.done(study.env_steps(env, seed))) for seed in study.spec.seeds}
    ranked = sorted(study.spec.seeds, key=lambda seed: (-done[seed], seed))
    return sorted(ranked[: TARGETS.get((study.name, env), 0)])


def fraction_left(run: Path, iterations: int) -> float:
    """The share of a train's iterations past its newest checkpoint in the export."""
    latest = latest_checkpoint_file(run)
    done = int(latest.stem.split("-")[1]) if latest is not None else 0
    return max(0.0, 1.0 - done / iterations)


def _measured_s(study: Study, env: str, method: str, kind: str) -> float | None:
    """The mean wall of this env's finished `kind` steps of `method` (crosses: any method's)."""
    steps = [s for s in study.env_steps(env) if s.kind == kind]
    walls = [study.wall_s(s) for s in study.done(steps) if kind == "cross" or s.method == method]
    return float(np.mean(walls)) if walls else None


def step_estimate(
    study: Study, step: Step, main: Study, probe: dict[str, Any] | None
) -> tuple[float | None, bool]:
    """A whole step's estimated core-seconds, and whether it is the main study's Hopper figure
    (a train's scaled by the probe's ratio for this env where there is one) for want of one
    measured here."""
    own = _measured_s(study, step.env_id, step.method, step.kind)
    if own is not None:
        return own, False
    hopper = _measured_s(main, "Hopper-v5", step.method, step.kind)
    if hopper is None:
        return None, False
    ratios = (probe or {}).get("ratio_to_reference", {}).get(step.env_id, {})
    ratio = ratios.get(step.method, 1.0) if step.kind == "train" else 1.0
    return hopper * float(ratio), True


def _lost_trains(study: Study, sd: StudyDir, pending: list[Step]) -> list[Step]:
    """The finished trains a pending step reads whose final checkpoint the export lacks, and
    their replacement's too: each needs a replacement train (--retrain-lost)."""
    by_id = {s.id: s for s in study.steps}
    lost = {}
    for need in (n for s in pending for n in s.needs if n in study.records):
        train = by_id[need]
        kept = [sd.final_checkpoint(train), sd.final_checkpoint(train, replacement=True)]
        if not any(p.is_file() for p in kept):
            lost[need] = train
    return [lost[k] for k in sorted(lost)]


def remaining(study: Study, env: str, main: Study, probe: dict[str, Any] | None) -> Remaining:
    seeds = target_seeds(study, env)
    pending = [s for s in study.env_steps(env) if s.seed in seeds and s.id not in study.records]
    out = Remaining()
    sd = StudyDir(study.root)
    sd.use_steps(study.steps)
    lost = _lost_trains(study, sd, pending)
    for step, replacement in [(s, False) for s in pending] + [(s, True) for s in lost]:
        estimate, from_hopper = step_estimate(study, step, main, probe)
        if replacement:
            out.replacements += 1
        else:
            out.counts[step.kind] += 1
        if estimate is None:
            out.unknown += 1
            continue
        if step.kind == "train":
            where = sd.replacement_dir if replacement else sd.run_dir
            left = fraction_left(
                where(env, step.method, step.seed),
                sd.train_iterations[(env, step.method, step.seed)],
            )
            out.part_trained["replacement" if replacement else "train"] += 0.0 < left < 1.0
            estimate *= left
        out.seconds += estimate
        out.from_hopper += from_hopper
    return out


def _noun_list(counts: dict[str, int]) -> list[str]:
    return [_count(n, KIND_NOUNS[k]) for k, n in counts.items() if n]


def remaining_line(study: Study, env: str, main: Study, probe: dict[str, Any] | None) -> str:
    seeds = target_seeds(study, env)
    head = f"- {study.name}, {env}, seeds {', '.join(map(str, seeds))}: "
    r = remaining(study, env, main, probe)
    parts = _noun_list(r.counts)
    if r.part_trained["train"]:
        parts[0] += f" ({r.part_trained['train']} part-trained)"
    if r.replacements:
        part = r.part_trained["replacement"]
        parts.append(
            _count(r.replacements, "replacement train")
            + (f" ({part} part-trained)" if part else "")
            + f" for {'a checkpoint' if r.replacements == 1 else 'checkpoints'} not kept"
        )
    if not parts:
        return head + "nothing left."
    listed = ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1]
    line = head + f"{listed}: about {_hours(r.seconds)}, {_num(r.seconds / 3600 / JOBS)} h "
    line += f"at --jobs {JOBS}."
    if r.from_hopper:
        line += (
            f" {r.from_hopper} of them from {main.name} Hopper-v5's means (trains scaled by the "
            "cost probe's ratio where it has one), none of their kind being measured here: a "
            "guide."
        )
    if r.unknown:
        line += f" {r.unknown} with nothing measured to go by are left out."
    return line


REMAINING_NOTE = (
    "What the targets still need, step by step: the pending steps of the seeds that would "
    "meet each target soonest (most steps done first), each at the mean wall time of the "
    "finished steps of its kind, method and env (a cross-validation: of any method), a "
    "part-trained run at the share of its iterations past its newest carried checkpoint; "
    "a finished train whose checkpoint a pending step reads but no sitting kept is trained "
    "again (`--retrain-lost`) at a train's cost."
)


def cost(studies: list[Study], probe: dict[str, Any] | None = None) -> list[str]:
    lines = ["## Cost (measured)", ""]
    if not any(s.records for s in studies):
        return lines + ["Nothing is measured yet: no step has finished.", ""]
    rows = [
        row
        for study in studies
        for env in study.spec.envs
        for m in _method_order(study.spec.methods)
        if (row := cost_row(study, env, m)) is not None
    ]
    head = ["study", "env", "method", "train wall (min)", "median iteration (s)"]
    head += ["env steps per run (M)"]
    head += ["agent steps per run (M)", "evaluation wall per step (min)"]
    main = studies[0]
    hopper = seed_cost_s(main, "Hopper-v5") if "Hopper-v5" in main.spec.envs else None
    return lines + [
        "From the exports: a train step's wall time is the sum of its iterations' "
        "(metrics.jsonl `wall_time_s`, every sitting's), its median iteration beside (what "
        "a busy spell of the machine moves least); an evaluation's is its record's "
        "(steps/<id>.json `wall_time_s`); env and agent steps are the train records'. "
        f"Means over the finished steps (n = steps). Steps ran {JOBS} at a time on a "
        f"{JOBS}-core machine, one core each (`--jobs {JOBS}`), so a step's wall time is "
        "its cost in core time.",
        "",
        *_table([*head, "cross-validation wall per step (min)"], rows),
        "",
        *(_missing_line(s, env, hopper, probe) for s, env in _pairs(studies)),
        "",
        REMAINING_NOTE,
        "",
        *(
            remaining_line(s, env, main, probe)
            for s, env in _pairs(studies)
            if env in s.spec.envs and (s.name, env) in TARGETS
        ),
        "",
    ]


# -- 6. the results per env ----------------------------------------------------------------


def _env_rows(table: dict[str, Any], env: str) -> list[dict[str, Any]]:
    return [r for r in table["rows"] if r["env_id"] == env]


def result_table(
    rows: list[dict[str, Any]], methods: tuple[str, ...], paper_env: str | None
) -> list[str]:
    """A row per disturbance, per method our cell (reproduction_report.fmt) and, with a
    `paper_env`, the paper's beside it (mean ± std, "-" where it has none)."""
    head = ["disturbance"]
    for m in methods:
        head += [f"{METHOD_LABELS[m]}: ours"] + (["paper"] if paper_env else [])
    body = []
    for r in rows:
        cells = [r["label"]]
        for m in methods:
            cells.append(fmt(r["cells"].get(m)))
            if paper_env:
                cells.append(fmt_paper(paper_env, r["row"], m))
        body.append(cells)
    return _table(head, body)


def verdict(test: dict[str, Any]) -> str:
    if test["p"] is None:
        return f"not tested (n = {test['n_reference']} vs {test['n_method']}: < 2 on a side)"
    return "significant" if test["p_adj"] < test["alpha"] else "not significant"


def _paper_diff(env: str | None, test: dict[str, Any]) -> float | None:
    """The paper's ROLAH minus the other method on this test's row (None: no such pair)."""
    paper = PAPER.get(env or "", {}).get(test["row"], {})
    ours, other = paper.get(test["reference"]), paper.get(test["method"])
    return None if ours is None or other is None else ours[0] - other[0]


def paper_difference(env: str | None, test: dict[str, Any]) -> str:
    """The paper's ROLAH minus the other method on this row, and whether it lies inside our
    interval of the difference ("-" where the paper has no pair, or we did not test)."""
    diff = _paper_diff(env, test)
    if diff is None:
        return "-"
    if test["p"] is None:
        return f"{diff:+.2f}"
    inside = test["diff_lower"] <= diff <= test["diff_upper"]
    return f"{diff:+.2f} ({'inside' if inside else 'outside'})"


def comparisons_table(tests: list[dict[str, Any]], paper_env: str | None = None) -> list[str]:
    """The tests of one env; with `paper_env`, the paper's difference beside each."""
    if not tests:
        return ["No test: ROLAH or every other method is missing here."]
    head = ["disturbance", "ROLAH minus", "difference", "95 % interval", "n (ROLAH, other)"]
    head += [*(["paper's difference"] if paper_env else []), "p", "p_adj", "verdict"]
    rows = [
        [
            t["row_label"],
            column_label(t["method"]),
            f"{t['diff']:+.3f}",
            "-" if t["p"] is None else f"[{t['diff_lower']:+.3f}, {t['diff_upper']:+.3f}]",
            f"{t['n_reference']}, {t['n_method']}",
            *([paper_difference(paper_env, t)] if paper_env else []),
            "-" if t["p"] is None else fmt_p(t["p"]),
            "-" if t["p_adj"] is None else fmt_p(t["p_adj"]),
            verdict(t),
        ]
        for t in tests
    ]
    family = max(t["family"] for t in tests)
    note = (
        "Welch's two-sided t test over seeds, p_adj Holm-corrected over the "
        f"{family} tests of this env (family-wise error 0.05), from report.json; the "
        "interval is the difference's 95 % Welch interval, per test (not adjusted), so a "
        "difference outside it is one these seeds argue against at the 5 % level."
    )
    if paper_env:
        note += (
            " The paper's difference is its Table 1's ROLAH minus the other method, in its "
            "own normalization (see Normalization): a guide to the size of the effect it "
            "reports, not a number on our scale."
        )
    return [note, "", *_table(head, rows)]


PAPER_SEEDS = 10
"""The seeds per method of the paper's tables (its appendix)."""
SEEDS_NOTE = (
    "A planning calculation from the same cells (worker/rl/power.py): sd is the two "
    "methods' pooled standard deviation over seeds, sqrt((sd_ROLAH^2 + sd_other^2) / 2); "
    "the detectable difference is the true difference the two-sided t test at 5 % finds "
    "{power} of the time with that many seeds a side (the pooled t test, which the "
    "Welch test above equals at equal n and spread); the seeds for the paper's difference "
    "are those a side that find it {power} of the time at 5 % for one test planned alone, "
    "and at 5 % / {family}, the first step of Holm over this env's {family} tests (> "
    "{most}: more than that). An sd from a few seeds is itself uncertain, so these are a "
    "guide to the order of the cost, not a promise."
)


def _pooled_sd(cells: dict[str, Any], test: dict[str, Any]) -> float | None:
    a, b = cells.get(test["reference"]), cells.get(test["method"])
    if not a or not b or a.get("std") is None or b.get("std") is None:
        return None
    sd = float(np.sqrt((a["std"] ** 2 + b["std"] ** 2) / 2.0))
    return sd if sd > 0.0 else None


def _seeds_cell(diff: float | None, sd: float, alpha: float) -> str:
    if diff is None:
        return "-"
    n = seeds_needed(diff, sd, alpha)
    return f"> {MAX_SEEDS}" if n is None else str(n)


def seeds_section(report: dict[str, Any], env: str) -> list[str]:
    """Per test of this env with a spread on both sides: the difference these seeds and
    the paper's would find, and the seeds the paper's difference would take."""
    cells = {r["row"]: r["cells"] for r in _env_rows(report["table"], env)}
    tests = _tests(report["comparisons"], env)
    head = [
        "disturbance",
        "ROLAH minus",
        "sd",
        "n a side",
        "detectable with n",
        f"with {PAPER_SEEDS}",
        "paper's difference",
        "seeds for it",
        "with Holm",
    ]
    body = []
    for t in tests:
        sd = _pooled_sd(cells.get(t["row"], {}), t)
        if sd is None or t["p"] is None:
            continue
        n, diff = min(t["n_reference"], t["n_method"]), _paper_diff(env, t)
        body.append(
            [
                t["row_label"],
                column_label(t["method"]),
                f"{sd:.3f}",
                str(n),
                f"{detectable_difference(sd, n):.3f}",
                f"{detectable_difference(sd, PAPER_SEEDS):.3f}",
                "-" if diff is None else f"{diff:+.2f}",
                _seeds_cell(diff, sd, t["alpha"]),
                _seeds_cell(diff, sd, t["alpha"] / t["family"]),
            ]
        )
    if not body:
        return []
    family = max(t["family"] for t in tests)
    note = SEEDS_NOTE.format(power=f"{POWER * 100:.0f} %", family=family, most=MAX_SEEDS)
    return ["#### How many seeds would decide it", "", note, "", *_table(head, body), ""]


def _tests(comparisons: dict[str, Any], env: str) -> list[dict[str, Any]]:
    return [t for t in comparisons["tests"] if t["env_id"] == env]


def cross_section(report: dict[str, Any], env: str) -> list[str]:
    cv = report.get("cross_validation") or {}
    table = cv.get("table") or {"rows": [], "columns": []}
    rows = _env_rows(table, env)
    if not rows:
        return []
    head = ["herd faced (its worst member)", *map(column_label, table["columns"])]
    body = [
        [
            r["label"].removeprefix("Cross-validation: worst of a "),
            *(fmt(r["cells"].get(c)) for c in table["columns"]),
        ]
        for r in rows
    ]
    return [
        "#### Cross-validation: each agent against another method's herd",
        "",
        "Same env and seed; a column per agent's method; cells as in Table 1. The "
        "diagonal, a method's agents against their own herds, is Table 1's "
        "self-cross-validation row, so each herd's row compares every agent against it.",
        "",
        *_table(head, body),
        "",
        *comparisons_table(_tests(cv["comparisons"], env)),
        "",
        *replacements_markdown([r for r in cv.get("replacements", []) if r["env_id"] == env]),
    ]


def figures(study: Study, report: dict[str, Any], doc: Path) -> list[str]:
    links = [
        f"[{name}]({_rel(study.root / 'report' / name, doc.parent)})"
        for name in report.get("figures", [])
    ]
    if not links:
        return []
    return [f"Figures of the {study.name} report (all its envs): " + ", ".join(links) + ".", ""]


def env_section(study: Study, env: str, title: str, doc: Path, paper: bool) -> list[str]:
    report = study.report
    assert report is not None
    rows = _env_rows(report["table"], env)
    methods = tuple(TABLE1_METHODS)
    paper_env = env if paper else None
    out = [f"### {title}", ""]
    if not paper:
        out += ["Ours only: this row has no paper numbers of its own, so no paper column.", ""]
    out += ["#### Table 1: return under disturbances", "", _cells_note(paper), ""]
    out += [*result_table(rows, methods, paper_env), ""]
    out += ["#### The ablation: ROLAH against ROLAH-all", ""]
    out += [*result_table(rows, ABLATION, paper_env), ""]
    out += ["#### ROLAH against each other method", ""]
    out += [*comparisons_table(_tests(report["comparisons"], env), paper_env), ""]
    out += seeds_section(report, env) if paper else []
    out += cross_section(report, env)
    gap = report["herd_gap"]
    gap_rows = [r for r in gap["rows"] if r["env_id"] == env]
    if gap_rows:
        out += ["#### Herd gap", "", f"{gap['definition']}.", ""]
        out += [*herd_gap_markdown({**gap, "rows": gap_rows}), ""]
    out += herd_ranking_section(report, env)
    return out + figures(study, report, doc)


HERD_RANKING_NOTE = (
    "Whether the herd's ranking, the worst-k choice, carries over from one phase of an "
    "iteration to the next and stands above the estimates' noise (docs/rl-core.md, the "
    f"herd's own diagnostics), from each run's metrics.jsonl: {DIAGNOSTICS_DEFINITION} "
    "Cells: each run's mean over iterations, then the mean [95 % interval] over runs "
    "(seeds)."
)


def herd_ranking_section(report: dict[str, Any], env: str) -> list[str]:
    """The herd diagnostics of report.json for this env (methods with a herd of 2 or more)."""
    rows = [d for d in report.get("herd_diagnostics", []) if d["env_id"] == env]
    if not rows:
        return []
    return [
        "#### The herd's ranking over training",
        "",
        HERD_RANKING_NOTE,
        "",
        *herd_diagnostics_markdown(rows),
        "",
    ]


def _cells_note(paper: bool) -> str:
    note = (
        "Ours: the mean over seeds of each run's normalized mean return [its 95 % interval "
        "over seeds] (n = seeds), raw mean return beside; one seed: no interval; - where no "
        "run has the test. A grid row takes one value per run, the mean or the 10th "
        "percentile of its grid's cells, then averages it over seeds like the other rows."
    )
    return note + (" The paper: mean ± std as its tables print them." if paper else "")


def _has_results(study: Study, env: str) -> bool:
    return study.report is not None and bool(_env_rows(study.report["table"], env))


def sections(main: Study, torso: Study, doc: Path) -> list[str]:
    """Per env of the main study (Hopper first), the torso study's row after its env's."""
    order: list[tuple[Study, str, str, bool]] = []
    for env in main.spec.envs:
        preset = _config(main.spec, env).adversary
        order.append((main, env, f"{env}: {preset} bodies ({main.name})", env in PAPER))
        if env in torso.spec.envs:
            preset = _config(torso.spec, env).adversary
            order.append((torso, env, f"{env}: the {preset} row ({torso.name})", False))
    out: list[str] = ["## Results per env", ""]
    skipped = [f"{s.name} {env}" for s, env, _, _ in order if not _has_results(s, env)]
    if skipped:
        out += ["No finished evaluation yet (see Coverage): " + ", ".join(skipped) + ".", ""]
    for study, env, title, paper in order:
        if _has_results(study, env):
            out += env_section(study, env, title, doc, paper)
    return out


# -- 7. the reading and the page ---------------------------------------------------------


def reading(results: Path) -> list[str]:
    path = results / READING
    text = path.read_text().rstrip("\n") if path.is_file() else NO_READING
    return ["## The reading", "", text, ""]


def build_page(results: Path, doc: Path, specs: Mapping[str, Path]) -> str:
    """The page's text: `results` holds the exports (results/NAME), `specs` each study's
    spec file (read only where a study has no export yet), `doc` where the page goes (its
    links are relative to it)."""
    studies = [load_study(results / name, specs[name]) for name in STUDIES]
    base = doc.parent.parent
    main, torso = studies
    builders: list[Callable[[], list[str]]] = [
        lambda: header(studies, base, doc),
        lambda: protocol(main, torso, base),
        lambda: normalization(studies),
        lambda: coverage(studies),
        lambda: cost(studies, load_probe(results)),
        lambda: sections(main, torso, doc),
        lambda: reading(results),
    ]
    return "\n".join(line for build in builders for line in build())


def write_page(results: Path, doc: Path, specs: Mapping[str, Path]) -> str:
    text = build_page(results, doc, specs)
    doc.write_text(text)
    return text
