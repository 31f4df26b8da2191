"""`rolah study`: a whole comparison (methods x seeds x envs) from one spec (issue 14).

    rolah study run SPEC.json --out DIR [--jobs N]   train, evaluate, cross-validate; resumable
                    [--envs ENV,...] [--seeds S,...] [--kinds K,...]   (only those steps now)
                    [--methods M,...]
    rolah study report DIR                           regenerate DIR/report/ from finished steps
    rolah study export DIR --to RESULTS              the finished steps' results, path-free
    rolah study carry DIR --to RESULTS               + the checkpoints a later sitting needs
    rolah study check SPEC.json                      validate a spec, list its steps
    rolah study submit SPEC.json --server URL [--wait]   queue it on a server's workers

`run` skips every step whose result DIR/steps/<id>.json exists, resumes a train step from
its run's latest checkpoint, and regenerates DIR/report/ (report.md, report.json, PNGs)
after each finished evaluation. docs/studies.md describes the spec and the directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from worker.rl.study.spec import StudyError, StudySpec
from worker.rl.study.steps import KINDS, Step


def load_spec(parser: argparse.ArgumentParser, path: str) -> StudySpec:
    """The spec of a JSON file; a bad one is an argparse error (exit 2) naming the field."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        parser.error(f"SPEC: cannot read {path}: {exc.strerror}")
    except json.JSONDecodeError as exc:
        parser.error(f"SPEC: {path} is not JSON: {exc}")
    try:
        return StudySpec.from_dict(data)
    except StudyError as exc:
        parser.error(f"{path}: {exc.path}: {exc.message}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rolah study", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the study's steps here (resumable)")
    run.add_argument("spec", metavar="SPEC.json")
    run.add_argument("--out", required=True, help="study directory (the store of results)")
    run.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="steps run at once, each in a subprocess with one rollout process; "
        "1 (default): one at a time, in this process",
    )
    run.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="N",
        help="start at most N pending steps, then stop (a later run goes on)",
    )
    run.add_argument(
        "--envs",
        metavar="ENV,...",
        help="run only these envs' steps now (the others stay pending; the plan is whole)",
    )
    run.add_argument(
        "--seeds",
        metavar="S,...",
        help="run only these seeds' steps now (e.g. 0,1,2; the others stay pending)",
    )
    run.add_argument(
        "--kinds",
        metavar="KIND,...",
        help="run only these kinds of step now (train, evaluate, gap, cross; the others stay "
        "pending): e.g. evaluate,cross to evaluate finished runs before training more",
    )
    run.add_argument(
        "--methods",
        metavar="METHOD,...",
        help="run only these methods' steps now (a cross step is its agent's method's): "
        "e.g. two runners on one DIR, each on its own method, never run a step twice",
    )
    run.add_argument(
        "--from",
        dest="seed_from",
        metavar="RESULTS",
        help="first copy in what RESULTS (an export, with carried checkpoints) holds and "
        "DIR lacks: a sitting on a new machine goes on where the last one stopped",
    )
    run.add_argument(
        "--retrain-lost",
        action="store_true",
        help="where a finished run's final checkpoint is gone and a step needs it, train a "
        "replacement (same config and seed) into METHOD-seedS.replacement/ and use that",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument(
        "--export",
        metavar="RESULTS",
        help="after each finished step, export the results there (as `rolah study export`)",
    )
    export = sub.add_parser("export", help="copy the finished steps' results, path-free")
    export.add_argument("dir", metavar="DIR")
    export.add_argument("--to", required=True, metavar="RESULTS", help="where to (committable)")
    carry = sub.add_parser(
        "carry",
        help="export, plus the checkpoints a later sitting needs (worker/rl/study/carry.py)",
    )
    carry.add_argument("dir", metavar="DIR")
    carry.add_argument("--to", required=True, metavar="RESULTS", help="where to (committable)")
    report = sub.add_parser("report", help="regenerate DIR/report/ from the finished steps")
    report.add_argument("dir", metavar="DIR")
    check = sub.add_parser("check", help="validate a spec and list its steps")
    check.add_argument("spec", metavar="SPEC.json")
    check.add_argument("--json", action="store_true", help="the steps as JSON")
    submit = sub.add_parser("submit", help="queue the study on a server (POST /api/v1/studies)")
    submit.add_argument("spec", metavar="SPEC.json")
    submit.add_argument("--server", default="http://127.0.0.1:8000", help="the API's URL")
    submit.add_argument(
        "--token-file",
        default="rolah-data/token",
        help="the server's token file (default ./rolah-data/token); ROLAH_TOKEN wins",
    )
    submit.add_argument("--wait", action="store_true", help="wait until every step has ended")
    return p


def run_submit(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from worker.study_client import SubmitError, read_token, submit, wait

    spec = load_spec(parser, args.spec)  # a bad spec is named before anything is sent
    try:
        token = read_token(args.token_file)
        study = submit(args.server, token, spec.to_dict())
        print(
            f"study {study['id']} ({study['name']}): {study['progress']['steps']} steps queued; "
            f"{args.server.rstrip('/')}/api/v1/studies/{study['id']}"
        )
        if args.wait:
            study = wait(args.server, token, int(study["id"]))
    except SubmitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0 if study["status"] in ("queued", "running", "succeeded") else 1


def _subset(
    parser: argparse.ArgumentParser, flag: str, text: str | None, allowed: list[Any], cast: Any
) -> set[Any]:
    """The comma-separated values of `flag` (all of `allowed` when not given)."""
    if text is None:
        return set(allowed)
    try:
        values = {cast(x.strip()) for x in text.split(",") if x.strip()}
    except ValueError:
        values = set()
    if not values or values - set(allowed):
        parser.error(f"{flag}: {text!r}: a comma-separated list among {allowed}")
    return values


def selection(
    parser: argparse.ArgumentParser,
    spec: StudySpec,
    envs: str | None,
    seeds: str | None,
    kinds: str | None = None,
    methods: str | None = None,
) -> Callable[[Step], bool] | None:
    """The steps --envs, --seeds, --kinds and --methods let run now; each value must be
    the spec's."""
    if envs is None and seeds is None and kinds is None and methods is None:
        return None
    env_ids = _subset(parser, "--envs", envs, list(spec.envs), str)
    seed_set = _subset(parser, "--seeds", seeds, list(spec.seeds), int)
    kind_set = _subset(parser, "--kinds", kinds, list(KINDS), str)
    method_set = _subset(parser, "--methods", methods, list(spec.methods), str)
    return lambda s: (
        s.env_id in env_ids and s.seed in seed_set and s.kind in kind_set and s.method in method_set
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "submit":
        return run_submit(parser, args)
    if args.command == "check":
        from worker.rl.study.steps import plan

        data = plan(load_spec(parser, args.spec))
        if args.json:
            print(json.dumps(data, indent=1))
        else:
            for s in data["steps"]:
                after = f"  after {', '.join(s['needs'])}" if s["needs"] else ""
                print(f"{s['id']}{after}")
            print(f"{len(data['steps'])} steps")
        return 0
    from worker.rl.study.local import StepError, run_study, write_study_report

    if args.command == "export":
        from worker.rl.study.export import export_study

        try:
            done = export_study(args.dir, args.to)
        except StepError as exc:
            parser.error(f"DIR: {exc}")
        print(f"exported {len(done)} steps to {args.to}")
        return 0
    if args.command == "carry":
        from worker.rl.study.carry import carry_checkpoints
        from worker.rl.study.export import export_study

        try:
            done = export_study(args.dir, args.to)
            carried = carry_checkpoints(args.dir, args.to)
        except StepError as exc:
            parser.error(f"DIR: {exc}")
        print(f"exported {len(done)} steps, carried {len(carried)} checkpoints to {args.to}")
        return 0
    if args.command == "report":
        try:
            rep = write_study_report(args.dir)
        except StepError as exc:
            parser.error(f"DIR: {exc}")
        if rep is None:
            print(f"no finished evaluation in {args.dir} yet; progress in {args.dir}/report/")
        else:
            print(f"report of {len(rep['runs'])} evaluations in {args.dir}/report/report.md")
        return 0
    spec = load_spec(parser, args.spec)
    if args.jobs < 1:
        parser.error("--jobs: must be at least 1")
    if args.max_steps is not None and args.max_steps < 0:
        parser.error("--max-steps: must be at least 0")
    select = selection(parser, spec, args.envs, args.seeds, args.kinds, args.methods)
    if args.seed_from:
        from worker.rl.study.carry import seed_study

        if not Path(args.seed_from, "steps.json").is_file():
            parser.error(f"--from: {args.seed_from} is not a study export (no steps.json)")
        print(f"copied {seed_study(args.seed_from, args.out)} files from {args.seed_from}")
    on_finished = None
    if args.export:
        from worker.rl.study.export import export_study

        def on_finished(_step: Any) -> None:
            export_study(args.out, args.export)

    try:
        outcome = run_study(
            spec,
            args.out,
            jobs=args.jobs,
            max_steps=args.max_steps,
            progress=not args.no_progress,
            on_finished=on_finished,
            select=select,
            retrain_lost=args.retrain_lost,
        )
    except StepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    report = Path(args.out, "report", "report.md")
    print(outcome.summary(spec.name, report if report.is_file() else None))
    for step_id, error in outcome.failed.items():
        print(f"failed: {step_id}: {error}", file=sys.stderr)
    if outcome.failed:
        return 1
    from worker.rl.study.stopping import STOPPED_RC

    return STOPPED_RC if outcome.stopped else 0


if __name__ == "__main__":
    sys.exit(main())
