"""The page's "Cost (measured)" section: the measured wall times per step and method, a
complete seed's cost, and what each of issue 16's targets still needs, step by step
(benchmarks/paper_page.py places it)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.paper_study import (
    JOBS,
    MAIN,
    PROBE,
    TARGETS,
    Study,
    coverage_of,
    fmt_mean_n,
    fmt_num,
    md_table,
    method_order,
    study_env_pairs,
)
from worker.rl.report import METHOD_LABELS
from worker.rl.run_dir import checkpoint_path, latest_checkpoint_file
from worker.rl.study.local import StudyDir
from worker.rl.study.steps import Step

# -- the measured cost ---------------------------------------------------------------


def _walls(study: Study, env: str, method: str, kind: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == kind]
    return [study.wall_s(s) for s in study.measured(steps)]


def _median_iteration(study: Study, env: str, method: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == "train"]
    return [float(np.median(t)) for s in study.done(steps) if (t := study.iteration_times(s))]


def _train_field(study: Study, env: str, method: str, key: str) -> list[float]:
    steps = [s for s in study.env_steps(env) if s.method == method and s.kind == "train"]
    values = [study.records[s.id].get(key) for s in study.done(steps)]
    return [float(v) for v in values if v is not None]


def cost_row(study: Study, env: str, method: str) -> list[str] | None:
    walls = {k: _walls(study, env, method, k) for k in KIND_NOUNS}
    if not any(walls.values()):
        return None
    env_steps = _train_field(study, env, method, "env_steps")
    agent_steps = _train_field(study, env, method, "agent_steps")
    return [
        study.name,
        env,
        METHOD_LABELS.get(method, method),
        fmt_mean_n(walls["train"], 60),
        fmt_mean_n(_median_iteration(study, env, method)),
        fmt_mean_n(env_steps, 1e6),
        fmt_mean_n(agent_steps, 1e6),
        fmt_mean_n(walls["evaluate"], 60),
        fmt_mean_n(walls["gap"], 60),
        fmt_mean_n(walls["cross"], 60),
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
    return f"{fmt_num(seconds / 3600)} core-hours"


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
    methods = method_order(study.spec.methods)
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


# -- what the targets still need ------------------------------------------------------


KIND_NOUNS = {
    "train": "train",
    "evaluate": "evaluation",
    "gap": "herd-gap point",
    "cross": "cross-validation",
}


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
    lost_points: int = 0
    """Herd-gap points whose checkpoint no sitting kept: they finish without running."""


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
    walls = [
        study.wall_s(s) for s in study.measured(steps) if kind == "cross" or s.method == method
    ]
    return float(np.mean(walls)) if walls else None


def gap_from_evaluations(study: Study, step: Step, env: str | None = None) -> float | None:
    """A herd-gap point's seconds from the run's method's finished evaluations of its env,
    where no point is measured yet: their undisturbed, own-herd and worst-adversary stages
    (results.json `timing_s`), the last scaled to the point's worst-adversary seeds; `env`:
    another env's evaluations instead."""
    n = int(step.config["worst_adversary_seeds"])
    parts = []
    for r in study.evals:
        t, worst = r.get("timing_s") or {}, r["disturbances"].get("worst_adversary")
        if r["env_id"] != (env or step.env_id) or r["method"] != step.method or not worst:
            continue
        seeds = len(worst["seed_returns"])
        parts.append(t.get("none", 0.0) + t.get("own_herd", 0.0) + t["worst_adversary"] * n / seeds)
    return float(np.mean(parts)) if parts else None


def step_estimate(
    study: Study, step: Step, main: Study, probe: dict[str, Any] | None
) -> tuple[float | None, bool]:
    """A whole step's estimated core-seconds, and whether it is the main study's Hopper figure
    (a train's scaled by the probe's ratio for this env where there is one) for want of one
    measured here. A herd-gap point with none measured: from the evaluations' stages."""
    own = _measured_s(study, step.env_id, step.method, step.kind)
    if own is not None:
        return own, False
    if step.kind == "gap" and (guess := gap_from_evaluations(study, step)) is not None:
        return guess, False
    if step.kind == "gap" and (guess := gap_from_evaluations(main, step, "Hopper-v5")) is not None:
        return guess, True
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


def gap_point_lost(study: Study, sd: StudyDir, step: Step) -> bool:
    """A pending herd-gap point whose checkpoint the export lacks and no sitting will write:
    its train finished, or went past the point (its carried checkpoint is later)."""
    assert step.iteration is not None
    run = sd.run_dir(step.env_id, step.method, step.seed)
    if checkpoint_path(run, step.iteration).is_file():
        return False
    if step.needs[0] in study.records:
        return True
    latest = latest_checkpoint_file(run)
    return latest is not None and int(latest.stem.split("-")[1]) > step.iteration


def remaining(study: Study, env: str, main: Study, probe: dict[str, Any] | None) -> Remaining:
    seeds = target_seeds(study, env)
    pending = [s for s in study.env_steps(env) if s.seed in seeds and s.id not in study.records]
    out = Remaining()
    sd = StudyDir(study.root)
    sd.use_steps(study.steps)
    lost = _lost_trains(study, sd, [s for s in pending if s.kind != "gap"])  # a point reads
    # an earlier checkpoint, never the final one a replacement stands in for
    points = [s for s in pending if s.kind == "gap" and gap_point_lost(study, sd, s)]
    out.lost_points = len(points)
    pending = [s for s in pending if s not in points]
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
    if r.lost_points:
        parts.append(
            _count(r.lost_points, "herd-gap point")
            + " whose checkpoint was not kept (they finish without running)"
        )
    if not parts:
        return head + "nothing left."
    listed = ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1]
    line = head + f"{listed}: about {_hours(r.seconds)}, {fmt_num(r.seconds / 3600 / JOBS)} h "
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
    "finished steps of its kind, method and env (a cross-validation: of any method; a "
    "herd-gap point, before one is measured: the same method's evaluations' own-herd and "
    "worst-adversary stages, the latter scaled to the point's seeds), a "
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
        for m in method_order(study.spec.methods)
        if (row := cost_row(study, env, m)) is not None
    ]
    head = ["study", "env", "method", "train wall (min)", "median iteration (s)"]
    head += ["env steps per run (M)"]
    head += ["agent steps per run (M)", "evaluation wall per step (min)"]
    head += ["herd-gap point wall (min)"]
    main = studies[0]
    hopper = seed_cost_s(main, "Hopper-v5") if "Hopper-v5" in main.spec.envs else None
    return lines + [
        "From the exports: a train step's wall time is the sum of its iterations' "
        "(metrics.jsonl `wall_time_s`, every sitting's), its median iteration beside (what "
        "a busy spell of the machine moves least); an evaluation's is its record's "
        "(steps/<id>.json `wall_time_s`), a herd-gap point's too (only those measured: "
        "one whose checkpoint was not kept finished without running); env and agent steps "
        "are the train records'. "
        f"Means over the finished steps (n = steps). Steps ran {JOBS} at a time on a "
        f"{JOBS}-core machine, one core each (`--jobs {JOBS}`), so a step's wall time is "
        "its cost in core time.",
        "",
        *md_table([*head, "cross-validation wall per step (min)"], rows),
        "",
        *(_missing_line(s, env, hopper, probe) for s, env in study_env_pairs(studies)),
        "",
        REMAINING_NOTE,
        "",
        *(
            remaining_line(s, env, main, probe)
            for s, env in study_env_pairs(studies)
            if env in s.spec.envs and (s.name, env) in TARGETS
        ),
        "",
    ]
