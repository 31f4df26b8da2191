"""Train again, at their own settings, the study's runs whose final checkpoint is lost.

    python benchmarks/retrain_lost.py [--study paper-table1] [--runs ENV/RUN,...]
    python benchmarks/retrain_lost.py carry [--study paper-table1]

benchmarks/restore_checkpoints.py marks a run "lost" when no version of its final
checkpoint is in the history. Such a run's agent and herd can still be measured (the worst
case, benchmarks/worst_case.py) by a replacement: the same TrainConfig (the export's
runs/ENV/RUN/config.json, seed included) trained again into
STORE/NAME-retrain/ENV/RUN.replacement, outside the tree. A stopped train resumes from its
latest checkpoint there, or from the one carried in the export
(docs/reproduction/NAME/runs/ENV/RUN.replacement/checkpoints/), so it spans sittings.

`carry` copies each unfinished replacement's latest checkpoint, its config.json and
metrics.jsonl into the export for the next sitting to commit (the older carried checkpoint
goes); a finished one is copied there with its final checkpoint slimmed to what an
evaluation loads (6 MB of 24 for a herd of ten), which restore_checkpoints
then finds in the history once committed (and which leaves the tree when its worst-case
units are done, docs/studies.md "What the carry costs").
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SUFFIX = ".replacement"


def lost_runs(store: Path) -> list[str]:
    """ENV/RUN of every run with neither a verified original nor a usable replacement
    (restored.json: "lost", or "unverified" where no version reproduces its evaluation)."""
    records = json.loads((store / "restored.json").read_text())
    usable = {
        f"{r['env_id']}/{r['run']}" for r in records if r["status"] in ("verified", "replacement")
    }
    return [
        f"{r['env_id']}/{r['run']}"
        for r in records
        if not r["run"].endswith(SUFFIX)
        and f"{r['env_id']}/{r['run']}" not in usable
        and f"{r['env_id']}/{r['run']}{SUFFIX}" not in usable
    ]


def _latest(run_dir: Path) -> Path | None:
    from worker.rl.run_dir import latest_checkpoint_file

    return latest_checkpoint_file(run_dir)


def retrain(export: Path, work: Path, run: str) -> int:
    """Train `run` (ENV/RUN) into work/ENV/RUN.replacement to its last iteration; returns
    the iteration it started from."""
    from worker.rl.cli_train import train_loop, trim_metrics
    from worker.rl.config import TrainConfig
    from worker.rl.run_dir import checkpoint_path
    from worker.rl.trainer import HerdTrainer

    config = TrainConfig.from_dict(json.loads((export / "runs" / run / "config.json").read_text()))
    config.num_procs = 1
    run_dir = work / f"{run}{SUFFIX}"
    if checkpoint_path(run_dir, config.iterations).is_file():
        return config.iterations
    carried = export / "runs" / f"{run}{SUFFIX}"
    if _latest(run_dir) is None and _latest(carried) is not None:
        for name in ("config.json", "metrics.jsonl"):
            (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(carried / name, run_dir / name)
        latest = _latest(carried)
        assert latest is not None
        (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        shutil.copy2(latest, run_dir / "checkpoints" / latest.name)
    latest = _latest(run_dir)
    if latest is not None:
        trainer = HerdTrainer.from_checkpoint(str(latest), num_procs=1)
        trim_metrics(run_dir / "metrics.jsonl", trainer.iteration)
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        trainer = HerdTrainer(config.validate())
        (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    start = trainer.iteration
    (run_dir / "config.json").write_text(json.dumps(trainer.config.to_dict(), indent=2) + "\n")
    with trainer:
        train_loop(trainer, run_dir, progress=False)
    return start


EVALUATION_KEYS = (
    *("format", "version", "system", "config", "iteration", "env_steps", "agent_steps"),
    *("elapsed_s", "agent", "normalizer", "herd"),
)
"""What an evaluation loads of a checkpoint (worker/rl/checkpoint.py load_agent, load_herd)."""


def slim_checkpoint(src: Path, dst: Path) -> None:
    """`src` with only EVALUATION_KEYS (and `slim`: it refuses to resume training)."""
    import torch

    from worker.rl.checkpoint import atomic_save

    archive = torch.load(src, map_location="cpu", weights_only=True)
    atomic_save(dst, {**{k: archive[k] for k in EVALUATION_KEYS}, "slim": True})


def _iterations(run_dir: Path) -> int:
    return int(json.loads((run_dir / "config.json").read_text())["iterations"])


def carry(export: Path, work: Path, runs: list[str]) -> list[dict[str, Any]]:
    """Copy each replacement's latest checkpoint and logs into the export: an unfinished
    one's whole (to resume), a finished one's final slimmed (to evaluate)."""
    from worker.rl.run_dir import checkpoint_path

    out = []
    for run in runs:
        run_dir = work / f"{run}{SUFFIX}"
        latest = _latest(run_dir)
        if latest is None:
            continue
        dest = export / "runs" / f"{run}{SUFFIX}"
        (dest / "checkpoints").mkdir(parents=True, exist_ok=True)
        for old in (dest / "checkpoints").glob("iter-*.pt"):
            if old.name != latest.name:
                old.unlink()
        finished = latest == checkpoint_path(run_dir, _iterations(run_dir))
        if finished:  # what the worst case reads of it: a quarter of the whole
            slim_checkpoint(latest, dest / "checkpoints" / latest.name)
        else:  # what a resume needs: all of it
            shutil.copy2(latest, dest / "checkpoints" / latest.name)
        for name in ("config.json", "metrics.jsonl"):
            shutil.copy2(run_dir / name, dest / name)
        out.append({"run": run, "checkpoint": str(dest / "checkpoints" / latest.name)})
        print(f"carried {run}{SUFFIX} at {latest.name}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", choices=["train", "carry"], default="train")
    p.add_argument("--study", default="paper-table1")
    p.add_argument("--store", default=str(ROOT.parent / "rolah-checkpoints"))
    p.add_argument("--runs", default=None, metavar="ENV/RUN,...", help="default: every lost run")
    args = p.parse_args(argv)
    export = ROOT / "docs" / "reproduction" / args.study
    store = Path(args.store)
    runs = args.runs.split(",") if args.runs else lost_runs(store / args.study)
    for run in runs:
        if not (export / "runs" / run / "config.json").is_file():
            p.error(f"--runs: {run} is not a run of {export / 'runs'}")
    work = store / f"{args.study}-retrain"
    if args.command == "carry":
        carry(export, work, runs)
        return 0
    for run in runs:
        start = retrain(export, work, run)
        print(f"{run}{SUFFIX}: trained from iteration {start}", flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
