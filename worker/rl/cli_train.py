"""`rolah train`: train an agent against an adversarial herd from the command line.

Writes DIR/config.json, DIR/metrics.jsonl (one IterationMetrics per line), the
same numbers as DIR/metrics.csv and TensorBoard event files in DIR
(worker/rl/metrics_sinks.py; `tensorboard --logdir DIR`), and
DIR/checkpoints/iter-NNNNNN.pt; `--resume` continues from the latest
checkpoint in DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from worker.rl.config import ConfigError, TrainConfig
from worker.rl.env_catalog import ENV_SPECS
from worker.rl.metrics_sinks import CSV_NAME, MetricsSinks
from worker.rl.options import add_arguments, values_from_args
from worker.rl.options import flag_of as _flag_of
from worker.rl.run_dir import checkpoint_path, latest_checkpoint_file


def flag_of(field_name: str) -> str:
    """The flag of a TrainConfig field (`--env` for env_id), for error messages."""
    return _flag_of(TrainConfig, field_name)


def build_parser() -> argparse.ArgumentParser:
    """One flag per TrainConfig option (worker/rl/config.py), plus the run's own flags."""
    p = argparse.ArgumentParser(prog="rolah train", description=__doc__)
    add_arguments(p, TrainConfig)
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from DIR's latest checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed flags (not yet validated).

    `--adversary-bodies feet` names the env's feet (docs/rl-core.md), here resolved
    to their body names so that the config stores, and validates, real bodies.
    """
    values = values_from_args(TrainConfig, args)
    spec = ENV_SPECS.get(values["env_id"])
    if spec is not None and values["adversary_bodies"] == ["feet"]:
        values["adversary_bodies"] = list(spec.feet_bodies)
    return TrainConfig.from_dict(values)


def trim_metrics(path: Path, last_iteration: int) -> None:
    """Drop metric lines past the checkpoint we resume from (no duplicates)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines() if line.strip()]
    kept = [line for line in kept if json.loads(line)["iteration"] <= last_iteration]
    path.write_text("".join(line + "\n" for line in kept))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args).validate()
    except ConfigError as exc:
        parser.error(f"{flag_of(exc.field)}: {exc.message}")
    run_dir = Path(args.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    from worker.rl.trainer import HerdTrainer  # after validation: imports torch and mujoco

    resume_from = latest_checkpoint_file(run_dir) if args.resume else None
    if args.resume and resume_from is None:
        parser.error(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    if resume_from is not None:
        trainer = HerdTrainer.from_checkpoint(str(resume_from), num_procs=args.num_procs)
        trainer.config.iterations = config.iterations
        trim_metrics(run_dir / "metrics.jsonl", trainer.iteration)
    else:
        trainer = HerdTrainer(config)
    (run_dir / "config.json").write_text(json.dumps(trainer.config.to_dict(), indent=2) + "\n")
    with trainer:
        train_loop(trainer, run_dir, progress=not args.no_progress)
    return 0


class TrainStopped(Exception):
    """train_loop's `should_stop` said so: the run stopped after an iteration, with a
    checkpoint at it (`iteration`), short of its last."""

    def __init__(self, iteration: int) -> None:
        super().__init__(f"stopped at iteration {iteration}, checkpointed there")
        self.iteration = iteration


def train_loop(
    trainer, run_dir: Path, progress: bool, should_stop: Callable[[], bool] | None = None
) -> None:
    """Run the trainer's remaining iterations into `run_dir`, a checkpoint every
    checkpoint_interval and at the last; where `should_stop()` is true after an iteration
    before the last, a checkpoint there too and TrainStopped (a resume goes on from it)."""
    from tqdm import tqdm

    c = trainer.config
    bar = tqdm(total=c.iterations, initial=trainer.iteration, disable=not progress, unit="it")
    sinks = MetricsSinks(run_dir / CSV_NAME, run_dir, start=trainer.iteration)
    with sinks, open(run_dir / "metrics.jsonl", "a") as log:
        while trainer.iteration < c.iterations:
            m = trainer.run_iteration()
            record = m.to_dict()
            log.write(json.dumps(record) + "\n")
            log.flush()
            sinks.write(record)
            if m.iteration % c.checkpoint_interval == 0 or m.iteration == c.iterations:
                trainer.save_checkpoint(str(checkpoint_path(run_dir, m.iteration)))
            bar.set_postfix_str(_summary(m), refresh=False)
            bar.update(1)
            if should_stop is not None and m.iteration < c.iterations and should_stop():
                if m.iteration % c.checkpoint_interval != 0:
                    trainer.save_checkpoint(str(checkpoint_path(run_dir, m.iteration)))
                bar.close()
                raise TrainStopped(m.iteration)
    bar.close()
    print(f"done: {trainer.iteration} iterations, checkpoints in {run_dir / 'checkpoints'}")


def _summary(m) -> str:
    parts = []
    if m.undisturbed_return is not None:
        parts.append(f"R={m.undisturbed_return:.1f}")
    if m.worst_k_mean is not None:
        parts.append(f"worst-k={m.worst_k_mean:.1f} {m.worst_k}")
    parts.append(f"kl={m.kl:.4f}")
    return " ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
