"""`rolah report RUN_OR_CHECKPOINT ... --out DIR`: several runs side by side (Table 1, Figs. 3-4).

Each input is a run directory (`rolah train --out`; its latest checkpoint is
evaluated), a checkpoint file (evaluated), or an evaluation (`rolah evaluate
--out` directory or its results.json, reused as is). Evaluations made here
go to DIR/evaluations/ with the evaluation flags below, except that the worst
adversary trains 10 seeds by default (the paper's; `--worst-adversary-seeds`
lowers it, 0 skips it). Writes DIR/report.md, DIR/report.json and its figures
(heatmaps.png, histograms.png, herd_gap.png, herd_diagnostics.png).
"""

from __future__ import annotations

import argparse
import shlex
import sys

from worker.rl.cli_evaluate import Bar, add_spec_arguments, check_spec, flag_of, spec_from_args
from worker.rl.eval_spec import SpecError

REPORT_WORST_ADVERSARY_SEEDS = 10
"""Worst-adversary seeds of the evaluations the report makes itself (the paper's 10;
`rolah evaluate` and the API keep 0, skip, as their default)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rolah report", description=__doc__, conflict_handler="resolve"
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="RUN_OR_CHECKPOINT",
        help="run dir, checkpoint, or evaluation dir / results.json",
    )
    add_spec_arguments(p)
    p.add_argument(  # replaces `rolah evaluate`'s flag (default 0) with the report's default
        "--worst-adversary-seeds",
        dest="worst_adversary_seeds",
        type=int,
        metavar="N",
        default=REPORT_WORST_ADVERSARY_SEEDS,
        help="Fresh adversaries trained against each frozen agent the report evaluates; "
        f"0 skips that test [default {REPORT_WORST_ADVERSARY_SEEDS}, the paper's]",
    )
    p.add_argument("--out", required=True, help="report directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    spec = spec_from_args(args)
    check_spec(parser, spec)
    from worker.rl.report import build_report, classify, resolve_inputs

    for path in args.inputs:
        try:
            classify(path)
        except ValueError as exc:
            parser.error(f"RUN_OR_CHECKPOINT: {exc}")
    bar = Bar(not args.no_progress)
    n = len(args.inputs)

    def progress(i: int, path: str, fraction: float, message: str) -> None:
        bar((i + fraction) / n, f"[{i + 1}/{n}] {message}")

    from worker.rl.checkpoint import CheckpointError

    try:
        results = resolve_inputs(args.inputs, spec, args.out, progress)
    except (CheckpointError, ValueError) as exc:
        if isinstance(exc, SpecError):
            parser.error(f"{flag_of(exc.key)}: {exc.message}")
        parser.error(f"RUN_OR_CHECKPOINT: {exc}")
    finally:
        bar.close()
    command = "rolah report " + " ".join(shlex.quote(a) for a in argv)
    report = build_report(results, args.out, command)
    print(f"report of {len(report['runs'])} evaluations in {args.out}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
