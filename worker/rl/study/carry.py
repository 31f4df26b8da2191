"""Carry a study from one machine to the next through the committed results.

    rolah study carry DIR --to RESULTS     after a sitting: what the next one needs
    rolah study run SPEC --out DIR --from RESULTS   before one: start from it

An export (worker/rl/study/export.py) holds finished steps' results but no checkpoints, so
a sitting on a machine that keeps nothing but the repository could not go on with a
half-trained run. `carry_checkpoints` adds to RESULTS, at the run's own path
(runs/ENV/RUN/checkpoints/iter-N.pt), only what a train that has not finished needs to
resume:

- for an unfinished train step, its newest checkpoint whole, with the run's config.json and
  metrics.jsonl;
- for a finished train step whose final checkpoint is gone and whose replacement train
  (`rolah study run --retrain-lost`, worker/rl/study/local.py) a step still needs and is
  half-trained, the replacement's newest, the same way;

and removes every carried checkpoint that is not one of these: a finished train's
checkpoints are never carried. Its pending evaluations, cross-validations and herd-gap
points must run in the sitting the train finished in; a later sitting runs them only from
a replacement train (`--retrain-lost`; a herd-gap point is then not measured). What a
carried checkpoint costs the repository: docs/studies.md. `seed_study` copies into DIR what
RESULTS holds and DIR lacks (records, run files, evaluations, carried checkpoints): the
runner then skips the finished steps and resumes the rest from those checkpoints.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from worker.rl.run_dir import latest_checkpoint_file
from worker.rl.study.export import RUN_FILES
from worker.rl.study.local import StudyDir
from worker.rl.study.steps import Step


def needed_checkpoints(sd: StudyDir, steps: list[Step]) -> set[Path]:
    """Relative path of each checkpoint a later sitting needs from `sd`: the newest of each
    unfinished train, and of each half-trained replacement a pending step waits for."""
    finished = {s.id for s in steps if sd.finished(s)}
    waiting = {n for s in steps if s.id not in finished for n in s.needs}
    out: set[Path] = set()
    for s in steps:
        if s.kind != "train":
            continue
        if s.id not in finished:
            latest = latest_checkpoint_file(sd.run_dir(s.env_id, s.method, s.seed))
        elif s.id in waiting:
            latest = _half_trained_replacement(sd, s)
        else:
            continue
        if latest is not None:
            out.add(latest.relative_to(sd.root))
    return out


def _half_trained_replacement(sd: StudyDir, train: Step) -> Path | None:
    """The newest checkpoint of a finished train's replacement (worker/rl/study/local.py,
    --retrain-lost) while the replacement has not finished; None otherwise."""
    replacement = sd.replacement_dir(train.env_id, train.method, train.seed)
    if sd.final_checkpoint(train).is_file() or not replacement.is_dir():
        return None
    if sd.final_checkpoint(train, replacement=True).is_file():
        return None
    return latest_checkpoint_file(replacement)


def carry_checkpoints(src: str | Path, dst: str | Path) -> list[str]:
    """Bring RESULTS' carried checkpoints up to date with DIR; returns the paths written."""
    source, target = StudyDir(src), StudyDir(dst)
    steps = source.load_steps()
    needed = needed_checkpoints(source, steps)
    written = []
    for rel in sorted(needed):
        out = target.root / rel
        if out.is_file():
            continue  # carried already
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source.root / rel, out)
        for name in RUN_FILES:  # the run's record of its training so far
            shutil.copyfile(source.root / rel.parents[1] / name, out.parents[1] / name)
        written.append(rel.as_posix())
    for old in sorted(target.root.glob("runs/*/*/checkpoints/*.pt")):
        if old.relative_to(target.root) not in needed:
            old.unlink()
    return written


def seed_study(results: str | Path, out: str | Path) -> int:
    """Copy into DIR each file of RESULTS that DIR lacks; returns how many. RESULTS' report
    and DIR's own files are left alone."""
    src, dst = Path(results), Path(out)
    if not (src / "steps.json").is_file():
        return 0
    copied = 0
    for path in sorted(src.rglob("*")):
        rel = path.relative_to(src)
        if not path.is_file() or rel.parts[0] == "report" or (dst / rel).exists():
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        tmp = (dst / rel).with_name(f"{rel.name}.{os.getpid()}.tmp")
        shutil.copyfile(path, tmp)  # then renamed: a runner starting beside this one
        os.replace(tmp, dst / rel)  # never reads a half-copied file
        copied += 1
    return copied
