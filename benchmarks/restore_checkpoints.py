"""Restore a study's final checkpoints from the repository's history, outside the tree.

    python benchmarks/restore_checkpoints.py [--study paper-table1] [--to DIR]

The checkpoints a study carried were committed while a step needed them and removed from the
tree later (docs/studies.md, "What the carry costs"); every version is still in the history.
For each run of the study's export (docs/reproduction/NAME/runs/ENV/RUN), this writes every
committed version of its final checkpoint to DIR/ENV/RUN/<blob>.pt, then picks the one whose
agent reproduces the run's committed evaluation: its undisturbed returns (5 episodes, the
mean action, evaluation seed 0) equal the ones in evaluations/ENV/RUN/results.json to 1e-6.
The pick is DIR/ENV/RUN/iter-NNNNNN.pt (a link); DIR/restored.json lists every run with
its status: "verified", "replacement" (a retrained agent; its own results are its cross
steps'), or "lost" (no version in the history: it must be trained again).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout


def versions(path: str) -> list[tuple[str, str]]:
    """(commit, blob) of every committed version of `path`, newest first, blobs unique."""
    out, seen = [], set()
    for commit in _git("log", "--all", "--format=%H", "--diff-filter=AM", "--", path).split():
        blob = _git("rev-parse", f"{commit}:{path}").strip()
        if blob not in seen:
            seen.add(blob)
            out.append((commit, blob))
    return out


def undisturbed_returns(path: str, episodes: int = 5) -> list[float]:
    from worker.rl.evaluation import evaluate_checkpoint

    spec = {
        "episodes": episodes,
        "grid": None,
        "noise": 0.0,
        "random_adversary": False,
        "own_herd": False,
        "num_procs": 1,
    }
    tmp = os.path.join(os.path.dirname(path), ".verify")
    results = evaluate_checkpoint(path, spec, tmp)
    return [float(r) for r in results["disturbances"]["none"]["returns"]]


def restore_run(export: Path, env: str, run: str, to: Path, iteration: int) -> dict[str, Any]:
    rel = export.relative_to(ROOT)
    name = f"iter-{iteration:06d}.pt"
    path = f"{rel}/runs/{env}/{run}/checkpoints/{name}"
    found = versions(path)
    if run == "none-seed2" and env == "Hopper-v5":  # the R-hat probe kept seed 2's baseline
        found += versions(f"{rel}-probes/before-rhat-fix/baseline-seed2-{name}")
    results = export / "evaluations" / env / run / "results.json"
    want = (
        json.loads(results.read_text())["disturbances"]["none"]["returns"]
        if (results.is_file())
        else None
    )
    record: dict[str, Any] = {"env_id": env, "run": run, "versions": len(found)}
    dest = to / env / run
    dest.mkdir(parents=True, exist_ok=True)
    for commit, blob in found:
        file = dest / f"{blob[:12]}.pt"
        if not file.is_file():
            data = subprocess.run(
                ["git", "cat-file", "blob", blob], cwd=ROOT, check=True, capture_output=True
            ).stdout
            file.write_bytes(data)
        ok = (
            want is None
            or max(abs(a - b) for a, b in zip(undisturbed_returns(str(file)), want, strict=True))
            < 1e-6
        )
        if ok:
            link = dest / name
            link.unlink(missing_ok=True)
            link.symlink_to(file.name)
            status = "replacement" if run.endswith(".replacement") else "verified"
            return {
                **record,
                "status": status,
                "commit": commit,
                "blob": blob,
                "checkpoint": str(link.relative_to(to)),
            }
    return {**record, "status": "lost" if not found else "unverified"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--study", default="paper-table1")
    p.add_argument("--to", default=str(ROOT.parent / "rolah-checkpoints"))
    p.add_argument("--iteration", type=int, default=500)
    args = p.parse_args(argv)
    export = ROOT / "docs" / "reproduction" / args.study
    to = Path(args.to) / args.study
    runs = sorted((e.name, r.name) for e in (export / "runs").iterdir() for r in e.iterdir())
    records = []
    for env, run in runs:
        rec = restore_run(export, env, run, to, args.iteration)
        print(f"{env} {run}: {rec['status']} ({rec['versions']} versions)", flush=True)
        records.append(rec)
    (to / "restored.json").write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote {to / 'restored.json'}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
