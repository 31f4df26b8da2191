"""`rolah evaluate CHECKPOINT --out DIR`: the robustness tests of Section 4 on one checkpoint.

Writes DIR/results.json, DIR/heatmap.png and DIR/histogram.png; see
docs/evaluation.md for every number in them.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from worker.rl.eval_spec import DEFAULT_GRID, NORMALIZATIONS, EvalSpec, SpecError

# spec key -> flag, where the flag is not the key with dashes
FLAG_OF = {
    "random_adversary": "--no-random-adversary",
    "adversary_deterministic": "--adversary-sample",
}


def flag_of(key: str) -> str:
    return FLAG_OF.get(key, "--" + key.replace("_", "-"))


def add_spec_arguments(p: argparse.ArgumentParser) -> None:
    """The evaluation options (shared with `rolah report`)."""
    d = EvalSpec()
    p.add_argument(
        "--grid",
        default=DEFAULT_GRID,
        help="mass=LO:HI:N,friction=LO:HI:N[,mass-body=NAME]; 'none' skips the grid",
    )
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes per cell/test")
    p.add_argument("--noise", type=float, default=d.noise, help="action-noise std; 0 skips")
    p.add_argument("--no-random-adversary", action="store_true", help="skip the random adversary")
    p.add_argument(
        "--worst-adversary-seeds",
        type=int,
        default=d.worst_adversary_seeds,
        help="fresh adversaries trained against the frozen agent; 0 skips",
    )
    p.add_argument("--worst-adversary-iterations", type=int, default=d.worst_adversary_iterations)
    p.add_argument(
        "--worst-adversary-batch-size",
        type=int,
        default=d.worst_adversary_batch_size,
        help="env steps per adversary per iteration; 0: the run's",
    )
    p.add_argument("--cross-herd", default=None, help="checkpoint of another run: its herd")
    p.add_argument("--normalization", default=d.normalization, choices=NORMALIZATIONS)
    p.add_argument(
        "--force-bound",
        type=float,
        default=d.force_bound,
        help="adversary force bound per axis; 0: the run's max_force*adv_fraction",
    )
    p.add_argument(
        "--adversary-sample",
        action="store_true",
        help="trained adversaries sample actions (default: their mean action)",
    )
    p.add_argument("--horizon", type=int, default=d.horizon, help="0: the run's horizon")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--num-procs", type=int, default=d.num_procs, help="rollout processes")


def spec_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "grid": args.grid,
        "episodes": args.episodes,
        "noise": args.noise,
        "random_adversary": not args.no_random_adversary,
        "worst_adversary_seeds": args.worst_adversary_seeds,
        "worst_adversary_iterations": args.worst_adversary_iterations,
        "worst_adversary_batch_size": args.worst_adversary_batch_size,
        "cross_herd": args.cross_herd,
        "normalization": args.normalization,
        "force_bound": args.force_bound,
        "adversary_deterministic": not args.adversary_sample,
        "horizon": args.horizon,
        "seed": args.seed,
        "num_procs": args.num_procs,
    }


def check_spec(parser: argparse.ArgumentParser, spec: dict[str, Any]) -> None:
    """Validate before any heavy work; a bad value is an argparse error naming its flag."""
    try:
        EvalSpec.from_dict(spec)
    except SpecError as exc:
        parser.error(f"{flag_of(exc.key)}: {exc.message}")
    if spec["cross_herd"] is not None and not os.path.isfile(spec["cross_herd"]):
        parser.error(f"--cross-herd: no such file: {spec['cross_herd']}")


class Bar:
    """A tqdm bar fed by progress(fraction, message)."""

    def __init__(self, enabled: bool) -> None:
        from tqdm import tqdm

        fmt = "{l_bar}{bar}| {elapsed}<{remaining}"
        self.bar = tqdm(total=1000, disable=not enabled, bar_format=fmt)

    def __call__(self, fraction: float, message: str) -> None:
        self.bar.n = int(round(1000 * fraction))
        self.bar.set_description_str(message[:60], refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rolah evaluate", description=__doc__)
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a checkpoint file (iter-*.pt)")
    add_spec_arguments(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    spec = spec_from_args(args)
    check_spec(parser, spec)
    if not os.path.isfile(args.checkpoint):
        parser.error(f"CHECKPOINT: no such file: {args.checkpoint}")
    from worker.rl.checkpoint import CheckpointError
    from worker.rl.evaluation import evaluate_checkpoint

    bar = Bar(not args.no_progress)
    try:
        results = evaluate_checkpoint(args.checkpoint, spec, args.out, bar)
    except CheckpointError as exc:
        parser.error(f"CHECKPOINT: {exc}")
    except SpecError as exc:
        parser.error(f"{flag_of(exc.key)}: {exc.message}")
    finally:
        bar.close()
    print(summary(results))
    print(f"results in {os.path.join(args.out, 'results.json')}")
    return 0


def summary(results: dict[str, Any]) -> str:
    norm = results["normalization"]
    lines = [
        f"{results['env_id']} {results['method']} iteration {results['iteration']}; "
        f"normalized = return / {norm['reference']:.1f} ({norm['normalization']})"
    ]
    for name, d in results["disturbances"].items():
        n = d["normalized_mean"]
        shown = "n/a" if n is None else f"{n:.3f}"
        lines.append(f"  {name:<17} return {d['mean']:9.1f} +- {d['std']:7.1f}  normalized {shown}")
    if results.get("grid"):
        g = results["grid"]
        flat = [v for row in g["returns"] for v in row]
        lines.append(
            f"  grid {len(g['friction'])}x{len(g['mass'])}: mean return {sum(flat) / len(flat):.1f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
