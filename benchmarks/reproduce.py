"""The paper's comparison as a study (issue 16's protocol), a thin wrapper of `rolah study`.

    python benchmarks/reproduce.py run [--spec studies/paper-table1.json] [--jobs N]
                                       [--max-steps N] [--envs E,...] [--seeds S,...]
                                       [--kinds K,...] [--methods M,...] [--retrain-lost]
    python benchmarks/reproduce.py carry [--spec ...]      (before a sitting ends)
    python benchmarks/reproduce.py report [--results DIR] [--page FILE]
    python benchmarks/reproduce.py report --spec SPEC [--results DIR]
    python benchmarks/reproduce.py report --earlier

`run` is `rolah study run SPEC --out runs/NAME --export docs/reproduction/NAME`: every step
(train, evaluate, cross-validate) resumes after any interruption, and each finished step's
results are exported, path-free and without checkpoints, to docs/reproduction/NAME/ (to
commit as they land; worker/rl/study/export.py). A machine keeps only the repository
between sittings, so before one ends, `carry` (`rolah study carry`) adds the checkpoints
the next sitting needs (the newest of each half-trained run, none of a finished one:
worker/rl/study/carry.py; a finished train's pending steps need `--retrain-lost` then),
and `run` starts from the committed export (`rolah study run --from`). `report`
regenerates, from those committed files alone, the report of each exported paper study
(docs/reproduction/paper-table1/ and docs/reproduction/paper-table1-torso/:
report/report.md, report.json, the figures, as `rolah study report DIR`), each study's
worst case where benchmarks/worst_case.py measured it
(docs/reproduction/NAME-worst-case/worst-case.json and docs/reproduction/worst-case.md),
then docs/reproduction.md, the paper-settings page (benchmarks/paper_page.py). `report
--spec SPEC` regenerates that one study's report only.
`report --earlier` regenerates docs/reproduction-earlier.md from the earlier, smaller
protocol's committed results (benchmarks/reproduction_report.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "studies" / "paper-table1.json"
PAGE = ROOT / "docs" / "reproduction.md"


def _name(spec: Path) -> str:
    return str(json.loads(spec.read_text())["name"])


def paper_report(results: Path, page: Path) -> int:
    """Each exported paper study's report (from ROOT, so report.md names the directory
    relative to it), then the paper-settings page."""
    from benchmarks import worst_case_page
    from benchmarks.paper_page import write_page
    from benchmarks.paper_study import STUDIES
    from worker.rl.cli_study import main as study

    results, page = results.resolve(), page.resolve()
    with contextlib.chdir(ROOT):
        for name in STUDIES:
            if (results / name / "steps.json").is_file():
                study(["report", os.path.relpath(results / name)])
            worst = results / f"{name}-worst-case"
            if (worst / "restored.json").is_file():  # the page reads its worst-case.json
                print(f"wrote {worst_case_page.write_page(results / name, worst)}")
    write_page(results, page, {name: ROOT / "studies" / f"{name}.json" for name in STUDIES})
    print(f"wrote {page}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the study (resumable), exporting each finished step")
    run.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="steps run at once")
    run.add_argument("--max-steps", type=int, default=None, metavar="N")
    run.add_argument("--runs", default=str(ROOT / "runs"), help="where checkpoints go")
    run.add_argument("--envs", metavar="E,...", help="only these envs' steps now")
    run.add_argument("--seeds", metavar="S,...", help="only these seeds' steps now")
    run.add_argument("--kinds", metavar="K,...", help="only these kinds of step now")
    run.add_argument("--methods", metavar="M,...", help="only these methods' steps now")
    run.add_argument(
        "--retrain-lost",
        action="store_true",
        help="a finished run whose checkpoint is gone: train a replacement for the steps "
        "that need it (`rolah study run --retrain-lost`)",
    )
    carry = sub.add_parser("carry", help="export, plus the checkpoints the next sitting needs")
    carry.add_argument("--runs", default=str(ROOT / "runs"), help="where checkpoints went")
    rep = sub.add_parser("report", help="regenerate the report from the committed results")
    rep.add_argument(
        "--earlier", action="store_true", help="docs/reproduction-earlier.md (earlier protocol)"
    )
    rep.add_argument("--page", default=str(PAGE), help="where the paper-settings page goes")
    for sp in (run, carry):
        sp.add_argument("--spec", default=str(SPEC), help="the study spec")
    rep.add_argument("--spec", default=None, help="report this study only (no page)")
    for sp in (run, carry, rep):
        sp.add_argument("--results", default=str(ROOT / "docs" / "reproduction"))
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from worker.rl.cli_study import main as study

    if args.command == "report" and args.earlier:
        from benchmarks.reproduction_report import write_report

        write_report(Path(args.results), ROOT / "docs" / "reproduction-earlier.md")
        return 0
    if args.command == "report" and args.spec is None:
        return paper_report(Path(args.results), Path(args.page))
    name = _name(Path(args.spec))
    results = os.path.relpath(Path(args.results) / name)
    if args.command == "report":
        return study(["report", results])
    out = str(Path(args.runs) / name)
    if args.command == "carry":
        return study(["carry", out, "--to", results])
    extra = [] if args.max_steps is None else ["--max-steps", str(args.max_steps)]
    for flag in ("envs", "seeds", "kinds", "methods"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag}", getattr(args, flag)]
    if args.retrain_lost:
        extra.append("--retrain-lost")
    if Path(results, "steps.json").is_file():  # a new machine goes on from the committed
        extra += ["--from", results]
    return study(
        ["run", args.spec, "--out", out, "--jobs", str(args.jobs), "--export", results, *extra]
    )


if __name__ == "__main__":
    sys.exit(main())
