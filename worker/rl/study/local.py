"""The local study runner (`rolah study run`): a directory as the store of finished steps.

    DIR/study.json                  the spec (StudySpec.to_dict)
    DIR/steps.json                  the expansion (worker/rl/study/steps.py, `plan`)
    DIR/steps/<id>.json             a finished step's result record (id, digest, ...)
    DIR/runs/ENV/METHOD-seedS/      each run (`rolah train`'s directory layout)
    DIR/runs/ENV/METHOD-seedS.replacement/   a finished run's replacement train, where
                                    its checkpoint was not kept (`--retrain-lost`)
    DIR/evaluations/ENV/RUN[.cross-SOURCE|.gap-iterI]/   each evaluation (`rolah evaluate`'s)
    DIR/logs/<id>.log               each step's output
    DIR/report/                     report.md, report.json, the PNGs, progress.json

A step is finished when its record exists with the step's digest (a record of another
digest is another protocol's: refused). A train step whose record is missing resumes
from its run's latest checkpoint; an evaluation starts over (it writes its results only
at its end). `--jobs 1` runs the steps in this process, more runs each step in a
subprocess (`python -m worker.rl.study.local DIR STEP_ID`), as many at once as
dependencies allow. After every finished evaluation the report is regenerated. SIGTERM
or SIGINT stops the runner without losing a finished iteration (worker/rl/study/stopping.py).

A herd-gap point (`gap` step) reads the run's checkpoint of its iteration, which the trainer
kept there (every checkpoint_interval). Where that checkpoint is gone (a sitting that
carried only the final one), the point cannot be measured any more without training the run
again: the step's record says so (`measured`: false, with the reason) and the report lists
it as not measured.

A finished train's final checkpoint is what its evaluation and cross-validations read. Where
it is gone (a sitting that did not carry it) and a step still needs it, `--retrain-lost`
trains a replacement: the same config and seed into METHOD-seedS.replacement/, once (a file
lock holds off a second step that needs it meanwhile). The step's record names the
replacements it used (`replacement_trains`) and their train time apart from its own wall
time; the report lists them, each with whether its training log matches the lost run's
(`replacement_diverges`): training is deterministic on one machine but not across CPUs, so
a replacement is either the same run again or another draw of the same protocol.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from worker.rl.config import TrainConfig
from worker.rl.run_dir import checkpoint_path, latest_checkpoint_file
from worker.rl.study.claims import (
    BUSY_RC,
    DONE_ELSEWHERE_RC,
    StepBusy,
    StepDoneElsewhere,
    claim,
)
from worker.rl.study.spec import StudyError, StudySpec
from worker.rl.study.steps import Step, expand, plan, topological_order
from worker.rl.study.stopping import CHILDREN, STOP, STOPPED_RC, StepStopped, stop_on_signals

RECORD_FORMAT = "rolah-study-step"
REPLACEMENT_SUFFIX = ".replacement"
"""A replacement train's run directory is its run's name plus this."""
RESUME_IGNORES = ("iterations", "num_procs", "extra")
"""TrainConfig fields a resumed run may differ in from its checkpoint's."""


class StepError(RuntimeError):
    """A step failed, or the directory holds a result it cannot use."""


def _write_json(path: Path, data: Any) -> None:
    """Write DATA to PATH atomically; the temp file is this process's own, so two runners
    sharing a study directory (split by --methods) never rename each other's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _slug(step_id: str) -> str:
    return step_id.replace("/", "__")


class StudyDir:
    """The paths of one study directory and the finished-step records in it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.train_iterations: dict[tuple[str, str, int], int] = {}
        """(env, method, seed) -> the run's iterations: where its final checkpoint is."""
        self.train_steps: dict[tuple[str, str, int], Step] = {}

    @property
    def spec_path(self) -> Path:
        return self.root / "study.json"

    @property
    def plan_path(self) -> Path:
        return self.root / "steps.json"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    def run_dir(self, env_id: str, method: str, seed: int) -> Path:
        return self.root / "runs" / env_id / f"{method}-seed{seed}"

    def replacement_dir(self, env_id: str, method: str, seed: int) -> Path:
        run = self.run_dir(env_id, method, seed)
        return run.with_name(run.name + REPLACEMENT_SUFFIX)

    def final_checkpoint(
        self, step: Step, method: str | None = None, replacement: bool = False
    ) -> Path:
        """The final checkpoint of the step's run (or of `method`'s run of its env and
        seed; of its replacement train's with `replacement`)."""
        m = method or step.method
        iterations = self.train_iterations[(step.env_id, m, step.seed)]
        where = self.replacement_dir if replacement else self.run_dir
        return checkpoint_path(where(step.env_id, m, step.seed), iterations)

    def train_step(self, step: Step, method: str) -> Step:
        """The train step of `method`'s run of the step's env and seed."""
        return self.train_steps[(step.env_id, method, step.seed)]

    def eval_dir(self, step: Step) -> Path:
        name = step.run_name + (f".cross-{step.source}" if step.kind == "cross" else "")
        if step.kind == "gap":
            name += f".gap-iter{step.iteration}"
        return self.root / "evaluations" / step.env_id / name

    def record_path(self, step: Step) -> Path:
        return self.root / "steps" / f"{_slug(step.id)}.json"

    def log_path(self, step: Step) -> Path:
        return self.root / "logs" / f"{_slug(step.id)}.log"

    def lock_path(self, step: Step) -> Path:
        return self.root / "locks" / f"{_slug(step.id)}.lock"

    # -- the plan -------------------------------------------------------------------

    def write_plan(self, spec: StudySpec) -> list[Step]:
        data = plan(spec)
        self.root.mkdir(parents=True, exist_ok=True)
        _write_json(self.spec_path, data["spec"])
        _write_json(self.plan_path, data)
        return self.load_steps()

    def load_steps(self) -> list[Step]:
        if not self.plan_path.is_file():
            raise StepError(f"{self.root}: not a study directory (no steps.json)")
        steps = [Step.from_dict(d) for d in json.loads(self.plan_path.read_text())["steps"]]
        return self.use_steps(steps)

    def use_steps(self, steps: list[Step]) -> list[Step]:
        """Take `steps` as the study's (where each run's final checkpoint lies)."""
        self.train_steps = {(s.env_id, s.method, s.seed): s for s in steps if s.kind == "train"}
        self.train_iterations = {
            key: int(s.config["iterations"]) for key, s in self.train_steps.items()
        }
        return steps

    def spec_dict(self) -> dict[str, Any]:
        return json.loads(self.spec_path.read_text())

    # -- records --------------------------------------------------------------------

    def record(self, step: Step) -> dict[str, Any] | None:
        """The step's result record; None while pending; StepError for another digest's."""
        path = self.record_path(step)
        if not path.is_file():
            return None
        data = json.loads(path.read_text())
        if data.get("digest") != step.digest:
            raise StepError(
                f"{path} holds {step.id} of another protocol (digest {data.get('digest')}, "
                f"this spec's {step.digest}); use another --out, or move that result away"
            )
        return data

    def finished(self, step: Step) -> bool:
        return self.record(step) is not None

    def write_record(self, step: Step, result: dict[str, Any], wall_time_s: float) -> None:
        now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        record = {
            "format": RECORD_FORMAT,
            "id": step.id,
            "digest": step.digest,
            "kind": step.kind,
            "finished_at": now,
            "wall_time_s": wall_time_s,
            **result,
        }
        _write_json(self.record_path(step), record)


# -- one step -------------------------------------------------------------------------


def execute_step(
    sd: StudyDir, step: Step, num_procs: int = 1, retrain_lost: bool = False
) -> dict[str, Any]:
    """Run one step in this process and write its record; returns the record's body. The
    record's wall time leaves out any replacement train's (recorded beside it). The step
    is claimed first: StepBusy where another runner holds it, StepDoneElsewhere where
    another runner has finished it (worker/rl/study/claims.py)."""
    with claim(sd.lock_path(step), step.id):
        if sd.finished(step):
            raise StepDoneElsewhere(f"{step.id} was finished by another runner")
        start = time.perf_counter()
        if step.kind == "train":
            result = _train(sd, step, num_procs)
        elif step.kind == "gap":
            result = _gap(sd, step, num_procs)
        else:
            result = _evaluate(sd, step, num_procs, retrain_lost)
        wall = time.perf_counter() - start - result.get("replacement_train_wall_time_s", 0.0)
        sd.write_record(step, result, wall)
    return result


def _train_run(config: TrainConfig, run_dir: Path, num_procs: int) -> int | None:
    """Train `config` into `run_dir` up to its final checkpoint, resuming from the latest
    one there; returns the iteration it resumed from (None: from scratch or already done)."""
    from worker.rl.cli_train import TrainStopped, train_loop, trim_metrics
    from worker.rl.trainer import HerdTrainer

    if checkpoint_path(run_dir, config.iterations).is_file():
        return None
    resumed_from = None
    run_dir.mkdir(parents=True, exist_ok=True)
    latest = latest_checkpoint_file(run_dir)
    if latest is not None:
        trainer = HerdTrainer.from_checkpoint(str(latest), num_procs=num_procs)
        _check_same_run(trainer.config, config, latest)
        trainer.config.iterations = config.iterations
        resumed_from = trainer.iteration
    else:
        trainer = HerdTrainer(config)
    # the log past the checkpoint resumed from; from scratch, all of it: a run whose
    # checkpoints were lost (an export carries a replacement's log without them)
    trim_metrics(run_dir / "metrics.jsonl", trainer.iteration)
    (run_dir / "config.json").write_text(json.dumps(trainer.config.to_dict(), indent=2) + "\n")
    with trainer:
        try:
            train_loop(trainer, run_dir, progress=False, should_stop=STOP.is_set)
        except TrainStopped as exc:
            raise StepStopped(f"{run_dir.name}: {exc}") from exc
    return resumed_from


def _train(sd: StudyDir, step: Step, num_procs: int) -> dict[str, Any]:
    config = TrainConfig.from_dict({**step.config, "num_procs": num_procs}).validate()
    run_dir = sd.run_dir(step.env_id, step.method, step.seed)
    final = checkpoint_path(run_dir, config.iterations)
    resumed_from = _train_run(config, run_dir, num_procs)
    last = _last_metrics(run_dir)
    return {
        "run_dir": os.path.relpath(run_dir, sd.root),
        "checkpoint": os.path.relpath(final, sd.root),
        "resumed_from_iteration": resumed_from,
        "iterations": config.iterations,
        "env_steps": last.get("env_steps"),
        "agent_steps": last.get("agent_steps"),
        "undisturbed_return": last.get("undisturbed_return"),
    }


def _check_same_run(stored: TrainConfig, wanted: TrainConfig, checkpoint: Path) -> None:
    a, b = stored.to_dict(), wanted.to_dict()
    diff = sorted(k for k in a if k not in RESUME_IGNORES and a[k] != b.get(k))
    if diff:
        raise StepError(
            f"{checkpoint} was trained with other {', '.join(diff)} than this study's run; "
            "move the run directory away to train it afresh"
        )


def _last_metrics(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "metrics.jsonl"
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()] if path.is_file() else []
    return json.loads(lines[-1]) if lines else {}


def _evaluate(sd: StudyDir, step: Step, num_procs: int, retrain_lost: bool) -> dict[str, Any]:
    from worker.rl.evaluation import evaluate_checkpoint

    methods = [step.method] + ([step.source] if step.kind == "cross" and step.source else [])
    found = [_checkpoint_of(sd, step, m, num_procs, retrain_lost) for m in methods]
    spec = {**step.config, "num_procs": num_procs}
    if step.kind == "cross":
        spec["cross_herd"] = str(found[1][0])
    out = sd.eval_dir(step)
    results = evaluate_checkpoint(str(found[0][0]), spec, str(out))
    replaced = sorted({os.path.relpath(path.parents[1], sd.root) for path, new, _ in found if new})
    extra: dict[str, Any] = {}
    if replaced:
        extra = {
            "replacement_trains": replaced,
            "replacement_train_wall_time_s": sum(seconds for _, _, seconds in found),
        }
    return {
        "results": os.path.relpath(out / "results.json", sd.root),
        "evaluation_wall_time_s": results.get("wall_time_s"),
        **extra,
    }


def _gap(sd: StudyDir, step: Step, num_procs: int) -> dict[str, Any]:
    """The herd gap at the run's checkpoint of the step's iteration; where it was not kept,
    a record saying so (`measured` false): no later sitting can measure it either."""
    from worker.rl.evaluation import evaluate_checkpoint

    assert step.iteration is not None
    path = checkpoint_path(sd.run_dir(step.env_id, step.method, step.seed), step.iteration)
    if not path.is_file():
        reason = "the run's checkpoint of that iteration was not kept"
        print(f"{step.id}: not measured: {reason} ({path})")
        return {"measured": False, "iteration": step.iteration, "reason": reason}
    out = sd.eval_dir(step)
    results = evaluate_checkpoint(str(path), {**step.config, "num_procs": num_procs}, str(out))
    return {
        "measured": True,
        "iteration": step.iteration,
        "results": os.path.relpath(out / "results.json", sd.root),
        "evaluation_wall_time_s": results.get("wall_time_s"),
    }


def _checkpoint_of(
    sd: StudyDir, step: Step, method: str, num_procs: int, retrain_lost: bool
) -> tuple[Path, bool, float]:
    """The final checkpoint of `method`'s run of the step's env and seed, whether it is a
    replacement train's, and the seconds spent training that replacement now."""
    own = sd.final_checkpoint(step, method)
    replacement = sd.final_checkpoint(step, method, replacement=True)
    if own.is_file():
        return own, False, 0.0
    if replacement.is_file():
        return replacement, True, 0.0
    train = sd.train_step(step, method)
    if not sd.finished(train):
        raise StepError(f"{step.id}: no checkpoint {own} (its train step is not finished)")
    if not retrain_lost:
        raise StepError(
            f"{step.id}: no checkpoint {own}: {train.id} finished but its checkpoint was not "
            "kept; --retrain-lost trains a replacement"
        )
    start = time.perf_counter()
    run_dir = replacement.parents[1]
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "train.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a second step needing it waits, then reads it
        config = TrainConfig.from_dict({**train.config, "num_procs": num_procs}).validate()
        _train_run(config, run_dir, num_procs)
    return replacement, True, time.perf_counter() - start


# -- the study ------------------------------------------------------------------------


@dataclass
class Outcome:
    """What one `run_study` call did."""

    total: int
    already: int
    ran: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    pending: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    """Steps a signal stopped before their end (worker/rl/study/stopping.py)."""
    busy: list[str] = field(default_factory=list)
    """Steps another runner was running (worker/rl/study/claims.py); also in `pending`."""

    @property
    def done(self) -> int:
        return self.already + len(self.ran)

    def summary(self, name: str, report: Path | None) -> str:
        text = (
            f"study {name}: {self.done}/{self.total} steps done "
            f"({len(self.ran)} run now, {self.already} already done)"
        )
        if self.failed:
            text += f", {len(self.failed)} failed"
        if self.stopped:
            text += f", {len(self.stopped)} stopped by a signal (a rerun resumes them)"
        if self.pending:
            text += f", {len(self.pending)} pending"
        if self.busy:
            text += f" ({len(self.busy)} of them running in another runner)"
        if self.done == self.total:
            text += "; all done"
        if report is not None:
            text += f"; report in {report}"
        return text


def _step_command(sd: StudyDir, step: Step, retrain_lost: bool = False) -> list[str]:
    command = [sys.executable, "-m", "worker.rl.study.local", str(sd.root), step.id]
    return command + (["--retrain-lost"] if retrain_lost else [])


def _run_in_subprocess(sd: StudyDir, step: Step, retrain_lost: bool) -> None:
    log = sd.log_path(step)
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = _step_command(sd, step, retrain_lost)
    with open(log, "a") as f:
        child = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, env=env)
        CHILDREN.add(child)
        try:
            rc = child.wait()
        finally:
            CHILDREN.discard(child)
    if rc == STOPPED_RC:
        raise StepStopped(f"{step.id} stopped by a signal; see {log}")
    if rc == BUSY_RC:
        raise StepBusy(f"{step.id} is running in another runner")
    if rc == DONE_ELSEWHERE_RC:
        raise StepDoneElsewhere(f"{step.id} was finished by another runner")
    if rc != 0:
        raise StepError(f"{step.id} failed (exit {rc}); see {log}")


def _run_here(sd: StudyDir, step: Step, retrain_lost: bool) -> None:
    log = sd.log_path(step)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f, contextlib.redirect_stdout(f):
        try:
            execute_step(sd, step, retrain_lost=retrain_lost)
        except StepStopped as exc:
            print(f"stopped by a signal: {exc}")
            raise
        except (StepBusy, StepDoneElsewhere) as exc:
            print(f"not run here: {exc}")
            raise
        except Exception as exc:
            import traceback

            traceback.print_exc(file=f)
            raise StepError(f"{step.id} failed: {exc}; see {log}") from exc


def run_study(
    spec: StudySpec,
    out: str | Path,
    jobs: int = 1,
    max_steps: int | None = None,
    progress: bool = True,
    report: bool = True,
    on_finished: Callable[[Step], None] | None = None,
    select: Callable[[Step], bool] | None = None,
    retrain_lost: bool = False,
) -> Outcome:
    """Run every pending step of the study in DIR, dependencies first, `jobs` at once;
    `max_steps` stops after starting that many (a test's interruption, or a sitting's
    share); `select` runs only the steps it accepts (a sitting's envs and seeds: the
    others stay pending, and the plan is the whole study's); `retrain_lost` trains a
    replacement for a finished run whose checkpoint is gone (the module's docstring). The
    report is regenerated after each finished evaluation."""
    from tqdm import tqdm

    sd = StudyDir(out)
    steps = sd.use_steps(topological_order(expand(spec)))
    done = {s.id for s in steps if sd.finished(s)}  # another protocol's record: StepError
    sd.write_plan(spec)  # after that check: a refused spec leaves the directory's plan
    outcome = Outcome(total=len(steps), already=len(done))
    pending = [s for s in steps if s.id not in done]
    skipped = [s for s in pending if select is not None and not select(s)]
    pending = [s for s in pending if s not in skipped]
    bar = tqdm(total=len(steps), initial=len(done), disable=not progress, unit="step")
    bar.set_description_str(f"study {spec.name}")
    run_one = _run_here if jobs == 1 else _run_in_subprocess
    failed: set[str] = set()
    started = 0
    running: dict[Future[None], Step] = {}
    stale = False
    """Finished steps the report does not show yet (herd-gap points not measured)."""
    with stop_on_signals(), ThreadPoolExecutor(max_workers=jobs) as pool:
        while True:
            while (
                len(running) < jobs
                and (max_steps is None or started < max_steps)
                and not STOP.is_set()
            ):
                ready = next((s for s in pending if all(n in done for n in s.needs)), None)
                if ready is None:
                    break
                pending.remove(ready)
                running[pool.submit(run_one, sd, ready, retrain_lost)] = ready
                started += 1
                bar.set_postfix_str(", ".join(s.id for s in running.values())[:80])
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                step = running.pop(future)
                try:
                    future.result()
                except StepStopped:
                    outcome.stopped.append(step.id)
                    pending.append(step)
                    continue
                except StepBusy:  # it and the steps that need it stay pending here
                    outcome.busy.append(step.id)
                    continue
                except StepDoneElsewhere:
                    done.add(step.id)
                    outcome.already += 1
                    bar.update(1)
                    continue
                except Exception as exc:  # one failed step must not stop the others
                    failed.add(step.id)
                    outcome.failed[step.id] = str(exc)
                    bar.write(f"error: {exc}", file=sys.stderr)
                    continue
                done.add(step.id)
                outcome.ran.append(step.id)
                bar.update(1)
                if on_finished is not None:
                    on_finished(step)
                if report and step.kind != "train":
                    stale = not _measured(sd, step)  # a point not measured: at the end
                    if not stale:
                        write_study_report(sd.root)
    if stale:
        write_study_report(sd.root)
    bar.close()
    outcome.pending = [s.id for s in pending + skipped] + outcome.busy
    return outcome


def _measured(sd: StudyDir, step: Step) -> bool:
    record = sd.record(step)
    return record is None or record.get("measured", True) is not False


# -- the report -----------------------------------------------------------------------


def _cross_table(
    crosses: list[dict[str, Any]],
    columns: list[str],
    interval: str,
    evals: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Cross-validation as a Table 1 of its own: a row per env and herd source, a column
    per method (the agent's), cells over seeds (report.table_cell). The diagonal, a
    method's agents against their own herds, is the evaluations' own_herd test (scored
    alike: report.md's self-cross-validation row), so each herd's row compares every
    agent against it, its own included."""
    from worker.rl.report import column_label, column_of, table_cell

    rows = []
    for env in sorted({r["env_id"] for r in crosses}):
        env_runs = [r for r in crosses if r["env_id"] == env]
        own = [r for r in evals or [] if r["env_id"] == env]
        sources = list(
            dict.fromkeys(r["disturbances"]["cross_herd"]["source_method"] for r in env_runs)
        )
        for source in sources:
            key = f"cross_herd:{source}"
            runs = [
                r for r in env_runs if r["disturbances"]["cross_herd"]["source_method"] == source
            ]
            cells = {
                c: table_cell([r for r in runs if column_of(r) == c], key, interval)
                if c != source
                else table_cell([r for r in own if column_of(r) == c], "own_herd", interval)
                for c in columns
            }
            label = f"Cross-validation: worst of a {source} herd"
            rows.append({"env_id": env, "row": key, "label": label, "cells": cells})
    return {"columns": columns, "labels": [column_label(c) for c in columns], "rows": rows}


def progress_of(sd: StudyDir, steps: list[Step]) -> dict[str, Any]:
    by_kind: dict[str, dict[str, int]] = {}
    pending = []
    for s in steps:
        k = by_kind.setdefault(s.kind, {"done": 0, "total": 0})
        k["total"] += 1
        if sd.finished(s):
            k["done"] += 1
        else:
            pending.append(s.id)
    return {
        "steps": len(steps),
        "done": len(steps) - len(pending),
        "by_kind": by_kind,
        "pending": pending,
    }


@dataclass
class StudyRecords:
    """A study's finished non-train steps' results, sorted by what the report does with
    them: evaluations (Table 1), cross-validations, herd-gap points, the points that could
    not be measured, and the steps that used replacement trains."""

    evals: list[dict[str, Any]] = field(default_factory=list)
    crosses: list[dict[str, Any]] = field(default_factory=list)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    not_measured: list[dict[str, Any]] = field(default_factory=list)
    replacements: list[dict[str, Any]] = field(default_factory=list)


def write_study_report(out: str | Path) -> dict[str, Any] | None:
    """Regenerate DIR/report/ from the finished evaluations (report.build_report: Table 1,
    comparisons, herd gap, herd diagnostics, figures) plus the cross-validation table and
    the study's progress; None (and only progress.json) before any evaluation finished."""
    sd = StudyDir(out)
    steps = sd.load_steps()
    records = _collect_records(sd, steps)
    progress = progress_of(sd, steps)
    sd.report_dir.mkdir(parents=True, exist_ok=True)
    _write_json(sd.report_dir / "progress.json", progress)
    if not records.evals:
        return None
    command = f"rolah study report {sd.root}"
    staging = sd.root / f"report.{os.getpid()}.tmp"  # beside report/: the same relative paths
    _drop_dead_staging(sd.root)
    try:
        rep = _build_study_report(staging, sd.spec_dict(), steps, progress, records, command)
        _publish(staging, sd.report_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return rep


def _collect_records(sd: StudyDir, steps: list[Step]) -> StudyRecords:
    """Every finished non-train step's results (each with its `_study_step`), sorted."""
    from worker.rl.report import load_results, run_dir_of

    records = StudyRecords()
    divergence: dict[str, int | None] = {}
    for s in steps:
        record = sd.record(s) if s.kind != "train" else None
        if record is None:
            continue
        if record.get("measured") is False:
            records.not_measured.append(_not_measured(s, record))
            continue
        if record.get("replacement_trains"):
            for run in record["replacement_trains"]:  # one comparison per run, not per step
                if run not in divergence:
                    divergence[run] = replacement_diverges(sd.root / run)
            runs = {run: divergence[run] for run in record["replacement_trains"]}
            records.replacements.append({"step": s.id, "env_id": s.env_id, "runs": runs})
        r = load_results(sd.root / record["results"])
        if r["_run_dir"] is None and r.get("checkpoint") and not os.path.isabs(r["checkpoint"]):
            r["_run_dir"] = run_dir_of(sd.root / r["checkpoint"])  # an export's relative path
        r["_study_step"] = s.id
        {"evaluate": records.evals, "gap": records.gaps}.get(s.kind, records.crosses).append(r)
    return records


def _drop_dead_staging(root: Path) -> None:
    """Remove the staging directories (report.PID.tmp) of processes no longer running (a
    runner killed while it regenerated the report), and this process's own; a live
    runner's beside this one is left alone."""
    for old in root.glob("report.*.tmp"):
        pid = old.name.split(".")[1]
        if pid.isdigit() and (int(pid) == os.getpid() or not _alive(int(pid))):
            shutil.rmtree(old, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _publish(staging: Path, report_dir: Path) -> None:
    """Move each file of `staging` into `report_dir` (os.replace: a reader never sees a
    half-written file), report.json last, so a reader of it finds the figures it names and
    never a report.json without the study's sections (the service serves this directory
    while workers regenerate it)."""
    files = sorted(p for p in staging.iterdir() if p.is_file())
    for path in sorted(files, key=lambda p: p.name == "report.json"):
        os.replace(path, report_dir / path.name)


def _build_study_report(
    out_dir: Path,
    spec: dict[str, Any],
    steps: list[Step],
    progress: dict[str, Any],
    records: StudyRecords,
    command: str,
) -> dict[str, Any]:
    """The study's report.json, report.md and figures, written into `out_dir`."""
    from worker.rl.report import (
        build_comparisons,
        build_report,
        column_of,
        comparisons_markdown,
        table_markdown,
    )
    from worker.rl.study.heldout import HELDOUT_NOTE, heldout_markdown, heldout_tests

    evals, crosses, replacements = records.evals, records.crosses, records.replacements
    interval = spec.get("report", {}).get("interval", "student-t")
    rep = build_report(evals, str(out_dir), command, interval)
    columns = list(rep["table"]["columns"])
    columns += [c for c in sorted({column_of(r) for r in crosses}) if c not in columns]
    cross = _cross_table(crosses, columns, interval, evals)
    cross_comparisons = build_comparisons(cross)
    heldout = heldout_tests(crosses)
    rep["study"] = {"name": spec.get("name"), "spec": spec, "progress": progress}
    rep["cross_validation"] = {
        "table": cross,
        "comparisons": cross_comparisons,
        "heldout": heldout,
        "replacements": replacements,
    }
    gap_lines = _gap_curve_section(rep, steps, records.gaps, evals, records.not_measured, out_dir)
    _write_json(out_dir / "report.json", rep)
    md = (out_dir / "report.md").read_text()
    kinds = ", ".join(f"{k} {v['done']}/{v['total']}" for k, v in progress["by_kind"].items())
    extra = [
        f"## Study {spec.get('name')}: {progress['done']}/{progress['steps']} steps done",
        "",
        f"Steps: {kinds}. A cell of a method whose steps are still pending counts the "
        "finished runs only (its n says how many).",
        "",
    ]
    if cross["rows"]:
        extra += [
            "## Cross-validation: each agent against the worst member of another method's herd",
            "",
            "Same seed and env; cells as in Table 1 (mean over seeds [95 % interval], n); "
            "the diagonal, a method's agents against their own herds, is Table 1's "
            "self-cross-validation row.",
            "",
            table_markdown(cross),
            "",
        ]
        if cross_comparisons["tests"]:
            extra += [*comparisons_markdown(cross_comparisons), ""]
        if heldout["tests"]:
            extra += [
                "### ROLAH against each method on the herds neither trained against",
                "",
                HELDOUT_NOTE,
                "",
                *heldout_markdown(heldout),
                "",
            ]
    extra += gap_lines + replacements_markdown(replacements)
    (out_dir / "report.md").write_text(md.replace("## Runs", "\n".join(extra) + "\n## Runs", 1))
    return rep


def _not_measured(step: Step, record: dict[str, Any]) -> dict[str, Any]:
    return {
        "env_id": step.env_id,
        "method": step.method,
        "train_seed": step.seed,
        "iteration": step.iteration,
        "reason": record.get("reason", "not measured"),
    }


def _gap_curve_section(
    rep: dict[str, Any],
    steps: list[Step],
    gaps: list[dict[str, Any]],
    evals: list[dict[str, Any]],
    not_measured: list[dict[str, Any]],
    out_dir: Path,
) -> list[str]:
    """The herd gap over training (worker/rl/gap_curve.py) into `rep` (`herd_gap_curve`,
    its figure in `figures`) and its report.md lines; nothing where the study has no
    herd-gap steps."""
    from worker.rl.eval_plots import gap_curve_figure
    from worker.rl.gap_curve import build_gap_curve, gap_curve_markdown

    gap_steps = [s for s in steps if s.kind == "gap"]
    if not gap_steps:
        return []
    n_seeds = int(gap_steps[0].config["worst_adversary_seeds"])
    interval = rep["study"]["spec"].get("report", {}).get("interval", "student-t")
    curve = build_gap_curve(gaps, evals, n_seeds, not_measured, interval)
    rep["herd_gap_curve"] = curve
    if any(row["iterations"] for row in curve["rows"]) and gaps:
        gap_curve_figure(curve, str(out_dir / "herd_gap_curve.png"))
        rep["figures"].append("herd_gap_curve.png")
    return [
        "## The herd gap over training",
        "",
        f"{curve['definition']}. {curve['last_point']}",
        "",
        *gap_curve_markdown(curve),
        *(["![herd gap over training](herd_gap_curve.png)", ""] if gaps else []),
    ]


LOGGED = ("episode_return", "env_steps", "agent_steps")
"""The metrics a replacement's training log is compared on with its run's: what training
itself computed (not undisturbed_return, an R-hat estimate whose code may have changed
between the two: the R-hat fix of docs/rl-core.md changed it, not the training)."""


def replacement_diverges(replacement: Path) -> int | None:
    """The first iteration at which a replacement train's metrics.jsonl differs from its
    run's (LOGGED, exactly); None where every iteration matches (the same run again:
    training is deterministic on a machine that computes as the first one did) or a
    log is missing (-1)."""
    from worker.rl.report import read_metrics

    own = replacement.with_name(replacement.name.removesuffix(REPLACEMENT_SUFFIX))
    if not all((d / "metrics.jsonl").is_file() for d in (own, replacement)):
        return -1
    a, b = read_metrics(own), read_metrics(replacement)
    for x, y in zip(a, b, strict=False):
        if any(x.get(k) != y.get(k) for k in LOGGED):
            return int(x["iteration"])
    return None if len(a) == len(b) else min(len(a), len(b)) + 1


def _divergence(first: int | None) -> str:
    if first is None:
        return "its training log matches the run's at every iteration: the same run again"
    if first < 0:
        return "no training log to compare"
    return f"its training log departs from the run's at iteration {first}: another draw"


def replacements_markdown(replacements: list[dict[str, Any]]) -> list[str]:
    """The steps that read a replacement train (`--retrain-lost`), as a list; [] if none."""
    if not replacements:
        return []
    lines = [
        "Steps that used a replacement train (the run's own checkpoint was not kept, so "
        "its config and seed trained again; training is deterministic on one machine but "
        "not across CPUs, so each replacement's log is compared with the run's "
        f"{', '.join(LOGGED)}):",
        "",
    ]
    for r in replacements:
        runs = "; ".join(f"{run} ({_divergence(first)})" for run, first in r["runs"].items())
        lines.append(f"- {r['step']}: {runs}")
    return [*lines, ""]


def main(argv: list[str] | None = None) -> int:
    """`python -m worker.rl.study.local DIR STEP_ID [--retrain-lost]`: one step, in this
    process (the runner's subprocess for --jobs above 1)."""
    args = list(sys.argv[1:] if argv is None else argv)
    retrain_lost = "--retrain-lost" in args
    args = [a for a in args if a != "--retrain-lost"]
    if len(args) != 2:
        print(
            "usage: python -m worker.rl.study.local DIR STEP_ID [--retrain-lost]", file=sys.stderr
        )
        return 2
    sd = StudyDir(args[0])
    by_id = {s.id: s for s in sd.load_steps()}
    if args[1] not in by_id:
        print(f"error: no step {args[1]} in {sd.plan_path}", file=sys.stderr)
        return 2
    with stop_on_signals():
        try:
            execute_step(sd, by_id[args[1]], retrain_lost=retrain_lost)
        except StepStopped as exc:
            print(f"stopped by a signal: {exc}")
            return STOPPED_RC
        except StepBusy as exc:
            print(f"not run here: {exc}")
            return BUSY_RC
        except StepDoneElsewhere as exc:
            print(f"not run here: {exc}")
            return DONE_ELSEWHERE_RC
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["StudyDir", "StudyError", "execute_step", "run_study", "write_study_report"]
