"""`rolah train`: train an agent against an adversarial herd from the command line.

Writes DIR/config.json, DIR/metrics.jsonl (one IterationMetrics per line) and
DIR/checkpoints/iter-NNNNNN.pt; `--resume` continues from the latest
checkpoint in DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from worker.rl.config import METHODS, OPTIMIZERS, ConfigError, TrainConfig

# TrainConfig field -> flag, where the flag is not the field with dashes.
FLAG_OF = {"env_id": "--env"}


def flag_of(field_name: str) -> str:
    return FLAG_OF.get(field_name, "--" + field_name.replace("_", "-"))


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        msg = f"expected integers separated by commas, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def _bodies(text: str) -> tuple[str, ...]:
    return (text,) if text in ("torso", "feet") else tuple(b for b in text.split(",") if b)


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    p = argparse.ArgumentParser(prog="rolah train", description=__doc__)
    p.add_argument("--env", default=d.env_id, help="Hopper-v5, Walker2d-v5 or HalfCheetah-v5")
    p.add_argument("--method", default=d.method, choices=METHODS)
    p.add_argument("--optimizer", default=d.optimizer, choices=OPTIMIZERS)
    p.add_argument("--herd-size", type=int, default=d.herd_size, help="m")
    p.add_argument("--worst-k", type=int, default=d.worst_k, help="k")
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="agent steps/iteration")
    p.add_argument("--adversary-batch-size", type=int, default=d.adversary_batch_size)
    p.add_argument("--estimation-batch-size", type=int, default=d.estimation_batch_size)
    p.add_argument("--envs-per-adversary", type=int, default=d.envs_per_adversary)
    p.add_argument("--horizon", type=int, default=d.horizon)
    p.add_argument(
        "--hidden-sizes", type=_int_list, default=d.hidden_sizes, help="e.g. 256,256,256"
    )
    p.add_argument("--adversary-bodies", type=_bodies, default=d.adversary_bodies,
                   help="torso (default), feet, or body names separated by commas")  # fmt: skip
    p.add_argument("--max-force", type=float, default=d.max_force)
    p.add_argument("--adv-fraction", type=float, default=d.adv_fraction)
    p.add_argument("--max-kl", type=float, default=d.max_kl)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--checkpoint-interval", type=int, default=d.checkpoint_interval)
    p.add_argument("--num-procs", type=int, default=d.num_procs, help="0: one per core")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from DIR's latest checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        env_id=args.env,
        method=args.method,
        optimizer=args.optimizer,
        herd_size=args.herd_size,
        worst_k=args.worst_k,
        iterations=args.iterations,
        batch_size=args.batch_size,
        adversary_batch_size=args.adversary_batch_size,
        estimation_batch_size=args.estimation_batch_size,
        envs_per_adversary=args.envs_per_adversary,
        horizon=args.horizon,
        hidden_sizes=args.hidden_sizes,
        adversary_bodies=args.adversary_bodies,
        max_force=args.max_force,
        adv_fraction=args.adv_fraction,
        max_kl=args.max_kl,
        seed=args.seed,
        checkpoint_interval=args.checkpoint_interval,
        num_procs=args.num_procs,
    )


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = sorted((run_dir / "checkpoints").glob("iter-*.pt"))
    return found[-1] if found else None


def checkpoint_path(run_dir: Path, iteration: int) -> Path:
    return run_dir / "checkpoints" / f"iter-{iteration:06d}.pt"


def _trim_metrics(path: Path, last_iteration: int) -> None:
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

    resume_from = latest_checkpoint(run_dir) if args.resume else None
    if args.resume and resume_from is None:
        parser.error(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    if resume_from is not None:
        trainer = HerdTrainer.from_checkpoint(str(resume_from), num_procs=args.num_procs)
        trainer.config.iterations = config.iterations
        _trim_metrics(run_dir / "metrics.jsonl", trainer.iteration)
    else:
        trainer = HerdTrainer(config)
    (run_dir / "config.json").write_text(json.dumps(trainer.config.to_dict(), indent=2) + "\n")
    with trainer:
        train_loop(trainer, run_dir, progress=not args.no_progress)
    return 0


def train_loop(trainer, run_dir: Path, progress: bool) -> None:
    from tqdm import tqdm

    c = trainer.config
    bar = tqdm(total=c.iterations, initial=trainer.iteration, disable=not progress, unit="it")
    with open(run_dir / "metrics.jsonl", "a") as log:
        while trainer.iteration < c.iterations:
            m = trainer.run_iteration()
            log.write(json.dumps(m.to_dict()) + "\n")
            log.flush()
            if m.iteration % c.checkpoint_interval == 0 or m.iteration == c.iterations:
                trainer.save_checkpoint(str(checkpoint_path(run_dir, m.iteration)))
            bar.set_postfix_str(_summary(m), refresh=False)
            bar.update(1)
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
