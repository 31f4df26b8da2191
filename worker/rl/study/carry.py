"""Carry a study from one machine to the next through the committed results.

    rolah study carry DIR --to RESULTS     after a sitting: what the next one needs
    rolah study run SPEC --out DIR --from RESULTS   before one: start from it

An export (worker/rl/study/export.py) holds finished steps' results but no checkpoints, so
a sitting on a machine that keeps nothing but the repository could not evaluate a run
trained by the sitting before, nor go on with a half-trained one. `carry_checkpoints`
adds to RESULTS, at the run's own path (runs/ENV/RUN/checkpoints/iter-N.pt):

- for a finished train step whose evaluations are not all finished, its final checkpoint
  slimmed to what an evaluation reads (`slim_checkpoint`: the agent, its normalizer, the
  herd; about a quarter of the whole);
- for an unfinished train step, its newest checkpoint whole (resumable), with the run's
  config.json and metrics.jsonl;
- for a pending herd-gap point (a `gap` step), the run's checkpoint of its iteration,
  slimmed, where this machine still has it (a half-trained run's newest stays whole);
- for a finished train step whose final checkpoint is gone but whose replacement train
  (`rolah study run --retrain-lost`, worker/rl/study/local.py) a step still needs, the
  replacement's checkpoint instead, as above, with its config.json and metrics.jsonl;

and removes a carried checkpoint no step needs any more. `seed_study` copies into DIR what
RESULTS holds and DIR lacks (records, run files, evaluations, carried checkpoints): the
runner then skips the finished steps and resumes the rest from those checkpoints.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from worker.rl.checkpoint import atomic_save
from worker.rl.run_dir import checkpoint_path, latest_checkpoint_file
from worker.rl.study.export import RUN_FILES
from worker.rl.study.local import REPLACEMENT_SUFFIX, StudyDir
from worker.rl.study.steps import Step

EVALUATION_KEYS = (
    "format",
    "version",
    "system",
    "config",
    "iteration",
    "env_steps",
    "agent_steps",
    "elapsed_s",
    "agent",
    "normalizer",
    "herd",
    "hazard_priors",
)
"""A checkpoint's entries an evaluation reads (worker/rl/checkpoint.py load_agent,
load_herd); a slimmed checkpoint has these only and cannot resume training."""


def slim_checkpoint(src: Path, dst: Path) -> None:
    """Write `src` with only EVALUATION_KEYS (and `slim`: True) to `dst`, atomically."""
    import torch

    archive = torch.load(src, map_location="cpu", weights_only=True)
    atomic_save(dst, {**{k: archive[k] for k in EVALUATION_KEYS if k in archive}, "slim": True})


def needed_checkpoints(sd: StudyDir, steps: list[Step]) -> dict[Path, bool]:
    """Relative path -> slim? of each checkpoint a later sitting needs from `sd`."""
    finished = {s.id for s in steps if sd.finished(s)}
    waiting = {n for s in steps if s.id not in finished for n in s.needs}
    out: dict[Path, bool] = {}
    for s in steps:
        if s.kind != "train":
            continue
        run = sd.run_dir(s.env_id, s.method, s.seed)
        if s.id in finished:
            if s.id in waiting:
                out.update(_final_or_replacement(sd, s))
            continue
        latest = latest_checkpoint_file(run)
        if latest is not None:
            out[latest.relative_to(sd.root)] = False
    for s in steps:
        if s.kind == "gap" and s.id not in finished and s.iteration is not None:
            path = checkpoint_path(sd.run_dir(s.env_id, s.method, s.seed), s.iteration)
            if path.is_file():
                rel = path.relative_to(sd.root)
                out[rel] = out.get(rel, True)  # whole where it is also a resume point
    return out


def _final_or_replacement(sd: StudyDir, train: Step) -> dict[Path, bool]:
    """A finished train's final checkpoint; where it is gone, its replacement train's
    (worker/rl/study/local.py, --retrain-lost): slimmed if finished, whole if half-trained."""
    final = sd.final_checkpoint(train)
    replacement = sd.replacement_dir(train.env_id, train.method, train.seed)
    if final.is_file() or not replacement.is_dir():
        return {final.relative_to(sd.root): True}
    done = sd.final_checkpoint(train, replacement=True)
    latest = done if done.is_file() else latest_checkpoint_file(replacement)
    return {} if latest is None else {latest.relative_to(sd.root): latest == done}


def carry_checkpoints(src: str | Path, dst: str | Path) -> list[str]:
    """Bring RESULTS' carried checkpoints up to date with DIR; returns the paths written."""
    source, target = StudyDir(src), StudyDir(dst)
    steps = source.load_steps()
    needed = needed_checkpoints(source, steps)
    written = []
    for rel, slim in sorted(needed.items()):
        out = target.root / rel
        if out.is_file() or not (source.root / rel).is_file():
            continue  # carried already, or gone here (an earlier carry let it go): no step
            # that needs it can run until its train runs again
        out.parent.mkdir(parents=True, exist_ok=True)
        if slim:
            slim_checkpoint(source.root / rel, out)
        else:
            shutil.copyfile(source.root / rel, out)
        if not slim or rel.parents[1].name.endswith(REPLACEMENT_SUFFIX):
            for name in RUN_FILES:  # a replacement's own record of its training, too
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
