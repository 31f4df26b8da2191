"""What a train of each method costs on each env of the paper study, as ratios to Hopper's,
measured in one run (issue 16: "say what it would cost" for the rows not run yet).

    python benchmarks/cost_probe.py [--iterations N] [--runs DIR] [--out DIR] [--spec SPEC]

It runs `rolah study run` on studies/paper-table1.json cut to one env, one method, seed 0
and N iterations (default 5): every method's train on Hopper, Walker2d and HalfCheetah, one
at a time (a method's three envs back to back), with the study's own code and settings
(batches of 4,000 agent and 4,000 adversary steps, the 3 x 256 networks, TRPO, the
rarl-paper bodies). From each run's metrics.jsonl it takes the median `wall_time_s` of the
iterations after the first (the first pays for the processes' start), and writes
`results.json` and a README beside it in --out (default
docs/reproduction/paper-table1-probes/cost/). A ratio to Hopper's, method by method, is
what carries over from this machine's load at the time to the study's: the paper page
(benchmarks/paper_page.py) multiplies the study's measured Hopper train times by it.
Only the train steps run (`--kinds train`); evaluations are not probed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "studies" / "paper-table1.json"
OUT = ROOT / "docs" / "reproduction" / "paper-table1-probes" / "cost"
REFERENCE_ENV = "Hopper-v5"
FORMAT = "rolah-cost-probe"


def probe_spec(spec: dict[str, Any], iterations: int, env: str, method: str) -> dict[str, Any]:
    """The study cut to one env, one method, seed 0 and `iterations` iterations,
    checkpointing only at the end (no cross-validation, no herd-gap points and no primary
    endpoints: only its train runs)."""
    cut = json.loads(json.dumps(spec))
    cut["name"] = f"{spec['name']}-cost-probe-{env}-{method}"
    cut["envs"], cut["methods"], cut["seeds"] = [env], [method], [0]
    cut["train"]["iterations"] = iterations
    cut["train"]["checkpoint_interval"] = iterations
    cut.setdefault("cross_validation", {})["methods"] = []
    cut.pop("herd_gap_curve", None)
    cut.get("report", {}).pop("primary", None)
    return cut


def probe(
    spec: dict[str, Any], iterations: int, runs: Path, study: Any
) -> dict[str, dict[str, list[float]]]:
    """Each method's train on each env in turn (the envs of one method back to back, so a
    change of the machine's load falls on all of them alike); every iteration's time."""
    times: dict[str, dict[str, list[float]]] = {env: {} for env in spec["envs"]}
    for method in spec["methods"]:
        for env in spec["envs"]:
            out = runs / f"{env}-{method}"
            out.mkdir(parents=True, exist_ok=True)
            path = out / "spec.json"
            path.write_text(json.dumps(probe_spec(spec, iterations, env, method), indent=1))
            if study(
                ["run", str(path), "--out", str(out / "study"), "--kinds", "train", "--no-progress"]
            ):
                raise SystemExit(f"the probe of {method} on {env} failed (see {out})")
            times[env][method] = iteration_times(out / "study" / "runs" / env / f"{method}-seed0")
    return times


def iteration_times(run_dir: Path) -> list[float]:
    from worker.rl.report import read_metrics

    return [float(r["wall_time_s"]) for r in read_metrics(run_dir)]


def summarize(
    times: dict[str, dict[str, list[float]]], iterations: int, command: str
) -> dict[str, Any]:
    """Median iteration (the first left out) per env and method, and its ratio to the
    reference env's for the same method."""
    median = {
        env: {m: float(np.median(t[1:] if len(t) > 1 else t)) for m, t in by.items()}
        for env, by in times.items()
    }
    ref = median.get(REFERENCE_ENV, {})
    ratio = {
        env: {m: v / ref[m] for m, v in by.items() if ref.get(m)} for env, by in median.items()
    }
    return {
        "format": FORMAT,
        "version": 1,
        "command": command,
        "iterations": iterations,
        "cpus": os.cpu_count(),
        "reference_env": REFERENCE_ENV,
        "iteration_times_s": times,
        "median_iteration_s": median,
        "ratio_to_reference": ratio,
    }


def readme(result: dict[str, Any]) -> str:
    rows = [
        f"| {env} | {m} | {s:.2f} | {result['ratio_to_reference'][env].get(m, float('nan')):.2f} |"
        for env, by in result["median_iteration_s"].items()
        for m, s in by.items()
    ]
    return "\n".join(
        [
            "# Cost probe: a train iteration of each method on each env",
            "",
            f"Made by `{result['command']}` (benchmarks/cost_probe.py): the paper study's "
            f"train steps cut to seed 0 and {result['iterations']} iterations, one at a time "
            f"on a {result['cpus']}-core machine, while the study's own steps ran beside "
            "it. The median iteration leaves out the first; the ratio is to "
            f"{result['reference_env']}'s median for the same method, measured in the same "
            "run. results.json holds every iteration's time.",
            "",
            "| env | method | median iteration (s) | ratio to Hopper |",
            "|---|---|---|---|",
            *rows,
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--iterations", type=int, default=5, help="iterations per train (>= 2)")
    p.add_argument("--runs", default=None, help="where the probe's runs go (default: a temp dir)")
    p.add_argument("--out", default=str(OUT), help="where results.json and README.md go")
    p.add_argument("--spec", default=str(SPEC), help="the study whose trains are probed")
    args = p.parse_args(argv)
    if args.iterations < 2:
        p.error("--iterations: at least 2 (the first iteration is left out)")
    sys.path.insert(0, str(ROOT))
    from worker.rl.cli_study import main as study

    spec = json.loads(Path(args.spec).read_text())
    runs = Path(args.runs or tempfile.mkdtemp(prefix="rolah-cost-probe-"))
    start = time.perf_counter()
    times = probe(spec, args.iterations, runs, study)
    command = f"python benchmarks/cost_probe.py --iterations {args.iterations}"
    if Path(args.spec).resolve() != SPEC:
        command += f" --spec {args.spec}"
    result = summarize(times, args.iterations, command)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "README.md").write_text(readme(result))
    print(readme(result))
    print(f"probe took {time.perf_counter() - start:.0f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
