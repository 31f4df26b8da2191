"""A study's results without its checkpoints: small, path-free files to commit.

    rolah study export DIR --to RESULTS

copies, for every finished step of DIR (a `rolah study run` directory), what its report
reads: study.json, steps.json, the step records (steps/<id>.json), each train step's
config.json and metrics.jsonl (a replacement train's too, where an evaluation used one),
each evaluation's results.json; every absolute path under
DIR in them becomes relative to DIR ("runs/Hopper-v5/rolah-seed0/checkpoints/..."), so
the files say nothing of the machine. Checkpoints, TensorBoard events, logs and figures
stay behind. `rolah study report RESULTS` then regenerates RESULTS/report/ from them
alone, the same tables as DIR's report. Run it after every finished step (`rolah study
run --export RESULTS` does) and a long study's results can be committed as they land: a
step already exported is copied again only if its record changed.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from worker.rl.study.local import StepError, StudyDir, _write_json
from worker.rl.study.steps import Step

RUN_FILES = ("config.json", "metrics.jsonl")


def relative_paths(data: Any, root: Path) -> Any:
    """`data` with every string that is an absolute path under `root` made relative to it."""
    if isinstance(data, dict):
        return {k: relative_paths(v, root) for k, v in data.items()}
    if isinstance(data, list):
        return [relative_paths(v, root) for v in data]
    if isinstance(data, str) and os.path.isabs(data):
        path = Path(data)
        if path == root or root in path.parents:
            return path.relative_to(root).as_posix()
    return data


def export_study(src: str | Path, dst: str | Path) -> list[str]:
    """Export every finished step of `src` not yet exported as it is now; returns their ids."""
    source, target = StudyDir(src), StudyDir(dst)
    steps = source.load_steps()
    root = source.root.resolve()
    target.root.mkdir(parents=True, exist_ok=True)
    _write_json(target.spec_path, source.spec_dict())
    _write_json(target.plan_path, json.loads(source.plan_path.read_text()))
    exported = []
    for step in steps:
        record = source.record(step)
        if record is None or _same_record(target, step, record):
            continue
        _export_step(source, target, step, record, root)
        exported.append(step.id)
    return exported


def _same_record(target: StudyDir, step: Step, record: dict[str, Any]) -> bool:
    path = target.record_path(step)
    if not path.is_file():
        return False
    try:
        return bool(json.loads(path.read_text()) == record)
    except json.JSONDecodeError:
        return False


def _export_step(
    source: StudyDir, target: StudyDir, step: Step, record: dict[str, Any], root: Path
) -> None:
    """The step's files first, its record last: an exported record means complete files."""
    if step.kind == "train":
        run = source.run_dir(step.env_id, step.method, step.seed)
        out = target.run_dir(step.env_id, step.method, step.seed)
        out.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if not (run / name).is_file():
                raise StepError(f"{step.id}: {run / name} is missing; cannot export the run")
            shutil.copyfile(run / name, out / name)
    elif "results" in record:  # a herd-gap point not measured has none
        results = json.loads((source.root / record["results"]).read_text())
        _write_json(target.root / record["results"], relative_paths(results, root))
        for run in record.get("replacement_trains", []):  # their training, on record
            (target.root / run).mkdir(parents=True, exist_ok=True)
            for name in RUN_FILES:
                if (source.root / run / name).is_file():
                    shutil.copyfile(source.root / run / name, target.root / run / name)
    path = target.record_path(step)
    _write_json(path, record)
