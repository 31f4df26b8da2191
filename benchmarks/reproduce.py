"""The reproduction study (issue 7): every method trained with TRPO, then evaluated.

    python benchmarks/reproduce.py run [--env Hopper-v5] [--seeds 0 1 2] [--jobs N]
    python benchmarks/reproduce.py report

`run` trains each method (none, rarl, rap, rolah, rolah-all) for each seed with the
same budget of agent env steps (`rolah train`), evaluates every final checkpoint
(`rolah evaluate`: the mass x friction grid, no disturbance, action noise, a random
adversary, the worst adversary trained from several seeds) and cross-validates every
agent against the herds of the other methods' runs of the same seed. Every step is a
subprocess; `--jobs` of them run at once (default: one per core, each with one rollout
process and one torch thread), so the same command uses all cores of a bigger machine.

It resumes: training continues from a run's latest checkpoint (`rolah train --resume`),
and a step whose result is stored is skipped. Checkpoints live in --runs (not committed);
the results that the report needs are small JSON files in --results (committed), so a
later sitting can add seeds or envs without the earlier checkpoints. A step that needs a
checkpoint this machine lacks (a seed's cross-validation, started in another sitting)
retrains that run first, from the same seed.

`report` writes docs/reproduction.md and its figures from the stored JSON only.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("none", "rarl", "rap", "rolah", "rolah-all")
HERD_METHODS = ("rarl", "rap", "rolah", "rolah-all")
ENVS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")

# The budget fitted to 2 cores (docs/reproduction.md says why). The paper: 500 iterations
# of 4,000 agent steps, m = 10, k = 3, 3 x 256, adversary batches of 4,000 steps.
TRAIN = {
    "iterations": 100,
    "batch_size": 4000,
    "adversary_batch_size": 1000,
    "herd_size": 10,
    "worst_k": 3,
    "envs_per_adversary": 4,
    "hidden_sizes": "256,256,256",
    "max_force": 100.0,
    "adv_fraction": 0.25,
    "checkpoint_interval": 10,
}
EVALUATE = {
    "grid": "mass=0.5:1.5:11,friction=0.5:1.5:11",
    "episodes": 2,
    "noise": 0.1,
    "worst_adversary_seeds": 5,
    "worst_adversary_iterations": 30,
    "worst_adversary_batch_size": 2000,
}
CROSS = {"episodes": 3}
WEAK = {
    "force_bound": 5.0,
    "episodes": 2,
    "worst_adversary_seeds": 5,
    "worst_adversary_iterations": 30,
    "worst_adversary_batch_size": 2000,
}
"""The worst adversary again, at 5 N per axis (RARL's Hopper max force): below the training
bound, where the 25 N one topples every agent (docs/reproduction.md)."""


@dataclass(frozen=True)
class Run:
    env_id: str
    method: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}-seed{self.seed}"


class Study:
    """Paths and steps of one study; every step is idempotent."""

    def __init__(self, runs_dir: Path, results_dir: Path, rolah: str) -> None:
        self.runs_dir = runs_dir
        self.results_dir = results_dir
        self.rolah = rolah

    def run_dir(self, run: Run) -> Path:
        return self.runs_dir / run.env_id / run.name

    def result(self, run: Run, kind: str) -> Path:
        return self.results_dir / run.env_id / f"{run.name}.{kind}.json"

    def final_checkpoint(self, run: Run) -> Path:
        n = TRAIN["iterations"]
        return self.run_dir(run) / "checkpoints" / f"iter-{n:06d}.pt"

    def _call(self, args: list[str], log_name: str) -> None:
        log = self.runs_dir / "logs" / f"{log_name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        with open(log, "a") as f:
            f.write(f"$ {' '.join(args)}\n")
            f.flush()
            rc = subprocess.call(args, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        if rc != 0:
            raise RuntimeError(f"{' '.join(args[:3])} failed ({rc}); see {log}")

    def train(self, run: Run) -> None:
        out = self.run_dir(run)
        if self.result(run, "train").exists() and self.final_checkpoint(run).exists():
            return
        if not self.final_checkpoint(run).exists():
            args = [self.rolah, "train", "--env", run.env_id, "--method", run.method]
            args += ["--seed", str(run.seed), "--num-procs", "1", "--out", str(out)]
            args += flags(TRAIN)
            if (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("iter-*.pt")):
                args.append("--resume")
            self._call(args + ["--no-progress"], f"{run.env_id}-{run.name}-train")
        write_json(self.result(run, "train"), train_summary(out))

    def _evaluate(self, run: Run, kind: str, options: list[str]) -> None:
        """`rolah evaluate` of the run's final checkpoint, stored as RUN.KIND.json; skipped
        when stored. The run is trained first if this machine lacks its checkpoint."""
        target = self.result(run, kind)
        if target.exists():
            return
        self.train(run)
        out = self.run_dir(run) / kind
        args = [self.rolah, "evaluate", str(self.final_checkpoint(run)), "--out", str(out)]
        self._call(args + options + ["--no-progress"], f"{run.env_id}-{run.name}-{kind}")
        write_json(target, portable(json.loads((out / "results.json").read_text())))

    def evaluate(self, run: Run) -> None:
        self._evaluate(run, "eval", flags(EVALUATE))

    def weak(self, run: Run) -> None:
        """The worst adversary at WEAK's force bound (no grid, noise or random adversary)."""
        self._evaluate(run, "weak", ONLY_DISTURBANCES + flags(WEAK))

    def cross(self, run: Run, source: Run) -> None:
        """The run's agent against the worst member of `source`'s herd."""
        if not self.result(run, f"cross-{source.method}").exists():
            self.train(source)  # its herd's checkpoint is needed too
        options = ONLY_DISTURBANCES + ["--worst-adversary-seeds", "0"]
        options += ["--episodes", str(CROSS["episodes"])]
        options += ["--cross-herd", str(self.final_checkpoint(source))]
        self._evaluate(run, f"cross-{source.method}", options)


def flags(options: dict[str, Any]) -> list[str]:
    """{"batch_size": 4000} -> ["--batch-size", "4000"]."""
    return [a for k, v in options.items() for a in ("--" + k.replace("_", "-"), str(v))]


ONLY_DISTURBANCES = ["--grid", "none", "--noise", "0", "--no-random-adversary"]
"""Evaluate flags that skip the grid, the action noise and the random adversary."""


def train_summary(run_dir: Path) -> dict[str, Any]:
    """The learning curve and cost of a finished run (metrics.jsonl, trimmed)."""
    keep: tuple[str, ...] = ("iteration", "env_steps", "agent_steps", "wall_time_s")
    keep += ("undisturbed_return", "episode_return", "worst_k_mean")
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    by_iteration = {r["iteration"]: r for r in rows}  # a resumed run may repeat an iteration
    curve = [{k: by_iteration[i].get(k) for k in keep} for i in sorted(by_iteration)]
    config = json.loads((run_dir / "config.json").read_text())
    return {
        "format": "rolah-reproduction-train",
        "config": config,
        "curve": curve,
        "env_steps": curve[-1]["env_steps"],
        "agent_steps": curve[-1]["agent_steps"],
        "train_wall_time_s": sum(r["wall_time_s"] for r in curve),
    }


def portable(results: dict[str, Any]) -> dict[str, Any]:
    """Evaluation results without this machine's absolute paths."""
    out = dict(results)
    out["checkpoint"] = Path(results["checkpoint"]).name
    cross = out.get("disturbances", {}).get("cross_herd")
    if cross is not None:
        cross["source"] = Path(cross["source"]).name
    if out.get("spec", {}).get("cross_herd"):
        out["spec"] = {**out["spec"], "cross_herd": Path(out["spec"]["cross_herd"]).name}
    return out


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def run_parallel(tasks: list[Callable[[], None]], jobs: int) -> list[str]:
    """Run every task on `jobs` threads (each task drives subprocesses); return the errors."""
    errors: list[str] = []

    def guarded(task: Callable[[], None]) -> None:
        try:
            task()
        except Exception as exc:  # one failed run must not stop the others
            errors.append(str(exc))
            print(f"error: {exc}", file=sys.stderr, flush=True)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(guarded, tasks))
    return errors


def check_protocol(results_dir: Path, env_id: str) -> None:
    """Results of another budget must not be mixed in: refuse, naming the difference."""
    path = results_dir / env_id / "protocol.json"
    protocol = {"train": TRAIN, "evaluate": EVALUATE, "cross": CROSS, "weak": WEAK}
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != json.loads(json.dumps(protocol)):
            sys.exit(f"error: {path} holds another protocol; move it away or match it")
    else:
        write_json(path, protocol)


def cmd_run(args: argparse.Namespace) -> int:
    """Seed by seed: train and evaluate every method, then cross-validate within the seed,
    so each finished seed is complete (its cross-validation needs only its own herds)."""
    study = Study(Path(args.runs), Path(args.results), args.rolah)
    check_protocol(study.results_dir, args.env)
    start = time.perf_counter()
    errors: list[str] = []
    for seed in args.seeds:
        runs = [Run(args.env, m, seed) for m in args.methods]
        runs.sort(key=lambda r: r.method not in HERD_METHODS)  # costly runs first
        errors += run_parallel([functools.partial(study.evaluate, r) for r in runs], args.jobs)
        crosses = [
            (r, Run(r.env_id, source, seed))
            for r in runs
            for source in HERD_METHODS
            if source != r.method and source in args.methods
        ]
        cross_tasks: list[Callable[[], None]] = [
            functools.partial(study.cross, r, s) for r, s in crosses
        ]
        errors += run_parallel(cross_tasks, args.jobs)
        errors += run_parallel([functools.partial(study.weak, r) for r in runs], args.jobs)
        print(f"seed {seed} done at {time.perf_counter() - start:.0f} s", flush=True)
    print(f"study steps done in {time.perf_counter() - start:.0f} s, {len(errors)} errors")
    return 1 if errors else 0


def cmd_report(args: argparse.Namespace) -> int:
    sys.path.insert(0, str(ROOT))
    from benchmarks.reproduction_report import write_report

    write_report(Path(args.results), Path(args.doc))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train, evaluate and cross-validate (resumable)")
    r.add_argument("--env", default="Hopper-v5", choices=ENVS)
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    r.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    r.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="steps run at once")
    r.add_argument("--runs", default=str(ROOT / "runs" / "reproduction"), help="checkpoints")
    r.add_argument("--rolah", default=shutil.which("rolah") or str(ROOT / ".venv/bin/rolah"))
    rep = sub.add_parser("report", help="write docs/reproduction.md from the stored results")
    rep.add_argument("--doc", default=str(ROOT / "docs" / "reproduction.md"))
    for sp in (r, rep):
        sp.add_argument("--results", default=str(ROOT / "docs" / "reproduction"), help="JSON")
    args = p.parse_args(argv)
    if args.command == "run" and args.jobs < 1:
        p.error("--jobs: must be at least 1")
    return cmd_run(args) if args.command == "run" else cmd_report(args)


if __name__ == "__main__":
    sys.exit(main())
