"""`rolah evaluate CHECKPOINT --out DIR`: the robustness tests of Section 4 on one checkpoint.

CHECKPOINT may also be a policy trained elsewhere: an SB3 .zip, an ONNX file or (with
`--policy-format torchscript`) a TorchScript module, with `--env` (docs/interop.md).
Writes DIR/results.json, DIR/heatmap.png and DIR/histogram.png (with a grid) and
DIR/worst_adversary.png (with a worst-adversary test); see docs/evaluation.md for
every number in them.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from worker.rl.eval_spec import EvalSpec, SpecError
from worker.rl.options import add_arguments, values_from_args
from worker.rl.options import flag_of as _flag_of


def flag_of(key: str) -> str:
    """The flag of an EvalSpec key (`--adversary-sample` for adversary_deterministic)."""
    return _flag_of(EvalSpec, key)


def add_spec_arguments(p: argparse.ArgumentParser) -> None:
    """The evaluation options, one flag per EvalSpec option (shared with `rolah report`)."""
    add_arguments(p, EvalSpec)


def spec_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The spec of parsed flags, keyed as EvalSpec (the grid as text); not yet validated."""
    return values_from_args(EvalSpec, args)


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
    p.add_argument(
        "checkpoint",
        metavar="CHECKPOINT",
        help="a checkpoint file (iter-*.pt), or an outside policy (.zip: sb3, .onnx: onnx, "
        "or as --policy-format says)",
    )
    add_spec_arguments(p)
    add_policy_arguments(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    from worker.rl.outside_policy import FORMATS

    g = p.add_argument_group("outside policies (docs/interop.md)")
    g.add_argument(
        "--policy-format",
        choices=FORMATS,
        default=None,
        help="CHECKPOINT is a policy of this format (default: from its suffix, .zip sb3, "
        ".onnx onnx; else a ROLAH checkpoint); torchscript runs the module's code",
    )
    g.add_argument("--env", default=None, help="the task of an outside policy (Hopper-v5, ...)")
    g.add_argument(
        "--obs-norm",
        default=None,
        metavar="JSON",
        help="observation normalization applied before the policy (VecNormalize statistics: "
        "obs_mean, obs_var, epsilon, clip_obs)",
    )


def _evaluate(parser: argparse.ArgumentParser, args: argparse.Namespace, spec: dict, bar: Bar):
    """Evaluate the checkpoint, or the outside policy the flags name."""
    from worker.rl.evaluation import evaluate_checkpoint, evaluate_policy
    from worker.rl.outside_policy import PolicyError, format_of, load_policy_file

    fmt = format_of(args.checkpoint, args.policy_format)
    if fmt is None:
        if args.env is not None or args.obs_norm is not None:
            parser.error("--env, --obs-norm: only for an outside policy (--policy-format)")
        return evaluate_checkpoint(args.checkpoint, spec, args.out, bar)
    if args.env is None:
        parser.error(f"--env: required for a {fmt} policy")
    try:
        policy = load_policy_file(args.checkpoint, fmt, args.env, args.obs_norm)
    except PolicyError as exc:
        parser.error(f"CHECKPOINT: {exc}")
    return evaluate_policy(policy, args.checkpoint, spec, args.out, bar)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    spec = spec_from_args(args)
    check_spec(parser, spec)
    if not os.path.isfile(args.checkpoint):
        parser.error(f"CHECKPOINT: no such file: {args.checkpoint}")
    if args.obs_norm is not None and not os.path.isfile(args.obs_norm):
        parser.error(f"--obs-norm: no such file: {args.obs_norm}")
    from worker.rl.checkpoint import CheckpointError

    bar = Bar(not args.no_progress)
    try:
        results = _evaluate(parser, args, spec, bar)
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
    at = results["iteration"]
    lines = [
        f"{results['env_id']} {results['method']} "
        f"{'(outside policy)' if at is None else f'iteration {at}'}; "
        f"normalized = return / {norm['reference']:.1f} ({norm['normalization']})"
    ]
    for name, d in results["disturbances"].items():
        n = d["normalized_mean"]
        shown = "n/a" if n is None else f"{n:.3f}"
        lines.append(f"  {name:<17} return {d['mean']:9.1f} +- {d['std']:7.1f}  normalized {shown}")
    gap = results.get("herd_gap") or {}
    if gap.get("value") is not None:
        lines.append(
            f"  herd gap          {gap['value']:9.1f} (own herd's worst member "
            f"{gap['own_herd_min']:.1f} - strongest fresh adversary "
            f"{gap['worst_adversary_min']:.1f})"
        )
    if results.get("grid"):
        g = results["grid"]
        flat = [v for row in g["returns"] for v in row]
        lines.append(
            f"  grid {len(g['friction'])}x{len(g['mass'])}: mean return {sum(flat) / len(flat):.1f}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
