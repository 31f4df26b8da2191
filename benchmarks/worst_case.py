"""The worst case of every agent of a study, and how strong the push must be.

    python benchmarks/worst_case.py crosses [--envs E,...]   every agent x every herd
    python benchmarks/worst_case.py warm [--envs E,...]      attackers warm-started from
                                                             the strongest members
    python benchmarks/worst_case.py sweep [--envs E,...]     fresh attackers on the
                                                             baseline's agents, 5-80 N
    python benchmarks/worst_case.py herd-sweep [--envs ...]  the baseline's ten strongest
                                                             herd members at 1.25-80 N
    python benchmarks/worst_case.py rescore [--envs ...]     each agent's three strongest
                                                             members on held-out episodes
    python benchmarks/worst_case.py report                   the page, from the files

The agents and herds are the study's final checkpoints restored from the history
(benchmarks/restore_checkpoints.py; its restored.json says which are verified, which are
retrained replacements and which are lost). Each unit of work (one agent's crosses, one
agent's warm start, one agent at one force) writes one JSON file under
docs/reproduction/NAME-worst-case/ and is skipped once its file exists, so a stopped run
goes on where it was; two processes can share the work (a unit is claimed by a lock file).
`report` reads only those files and the study's export (docs/reproduction/NAME/).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
HERD_METHODS = ("rarl", "rap", "rolah", "rolah-all")
FORCES = (5.0, 10.0, 20.0, 40.0, 80.0)
"""The fresh attackers' forces (a sitting may skip some: a unit's lock file claims it)."""
HERD_FORCES = (1.25, 2.5, 5.0, 10.0, 20.0, 40.0, 80.0)
HERD_MEMBERS = 10
"""Per baseline agent, its ten strongest herd members at 5 N (crosses) face it at each force."""
WARM_STARTS = 1
"""Attackers warm-started per agent: from its strongest herd member (crosses); the first
sitting started three on Hopper's baseline seed 0 (its file says so)."""

BASE_SPEC: dict[str, Any] = {
    "episodes": 5,
    "grid": None,
    "noise": 0.0,
    "random_adversary": False,
    "own_herd": False,
    "num_procs": 1,
    "seed": 0,
    "normalization": "reference",
}
WARM_SPEC: dict[str, Any] = {
    **BASE_SPEC,
    "worst_adversary_iterations": 100,
    "worst_adversary_min_iterations": 20,
    "worst_adversary_patience": 15,
    "worst_adversary_batch_size": 2000,
}
SWEEP_SPEC: dict[str, Any] = {
    **BASE_SPEC,
    "random_adversary": True,
    "worst_adversary_seeds": 3,
    "worst_adversary_iterations": 100,
    "worst_adversary_min_iterations": 30,
    "worst_adversary_patience": 20,
    "worst_adversary_batch_size": 4000,
}


class Runs:
    """The restored checkpoints of one study (restored.json) and the labels of their runs."""

    def __init__(self, store: Path) -> None:
        self.store = store
        self.records = json.loads((store / "restored.json").read_text())

    def path(self, rec: dict[str, Any]) -> str:
        return str(self.store / rec["checkpoint"])

    def usable(self, env: str) -> list[dict[str, Any]]:
        return [
            r
            for r in self.records
            if r["env_id"] == env and r["status"] in ("verified", "replacement")
        ]

    def agents(self, env: str) -> list[dict[str, Any]]:
        """Table 1's agents: each run's verified original, else its replacement if any."""
        usable = {r["run"]: r for r in self.usable(env)}
        out = []
        for run in sorted(
            {r["run"].removesuffix(".replacement") for r in self.records if r["env_id"] == env}
        ):
            if run in usable:
                out.append(usable[run])
            elif f"{run}.replacement" in usable:
                out.append(usable[f"{run}.replacement"])
        return out

    def herds(self, env: str) -> list[dict[str, Any]]:
        """Every usable run with a herd, replacements included (each is a herd tried)."""
        return [r for r in self.usable(env) if r["run"].rsplit("-seed", 1)[0] in HERD_METHODS]

    def labels(self) -> dict[str, str]:
        return {self.path(r): f"{r['env_id']}/{r['run']}" for r in self.usable_all()}

    def usable_all(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r["status"] in ("verified", "replacement")]


def _claim(file: Path) -> bool:
    """True if this process may compute `file` (absent and not locked by another)."""
    return not file.is_file() and _lock(file)


def _lock(file: Path) -> bool:
    """True if this process now holds `file`'s lock (released by `_write`)."""
    file.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(f"{file}.lock", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _write(file: Path, data: dict[str, Any], labels: dict[str, str]) -> None:
    from worker.rl.jsonsafe import json_safe

    text = json.dumps(json_safe(data), indent=1)
    for path, label in sorted(labels.items(), key=lambda kv: -len(kv[0])):
        text = text.replace(json.dumps(path), json.dumps(label))
    tmp = file.with_suffix(".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, file)
    Path(f"{file}.lock").unlink(missing_ok=True)


def _units(
    runs: Runs, envs: list[str], out: Path, kind: str
) -> Iterator[tuple[dict[str, Any], Path]]:
    for env in envs:
        for agent in runs.agents(env):
            yield agent, out / kind / env / f"{agent['run']}.json"


Compute = Callable[[dict[str, Any], dict[str, Any] | None], dict[str, Any]]
"""One unit: (the agent's restored.json record, its crosses or None) -> the file's data."""


def _run_units(
    runs: Runs,
    envs: list[str],
    out: Path,
    kind: str,
    compute: Compute,
    *,
    needs_crosses: bool = True,
    baseline_only: bool = False,
) -> None:
    """Every agent's unit of `kind` not done or claimed yet, one after another."""
    labels = runs.labels()
    for agent, file in _units(runs, envs, out, kind):
        cross_file = out / "crosses" / agent["env_id"] / f"{agent['run']}.json"
        if baseline_only and not agent["run"].startswith("none-"):
            continue
        if needs_crosses and not cross_file.is_file():
            continue
        if not _claim(file):
            continue
        crosses = json.loads(cross_file.read_text()) if needs_crosses else None
        t = time.perf_counter()
        data = compute(agent, crosses)
        data["wall_time_s"] = time.perf_counter() - t
        data["agent_status"] = agent["status"]
        _write(file, data, labels)
        print(f"{kind} {agent['env_id']} {agent['run']}: {data['wall_time_s']:.0f} s", flush=True)


def strongest_members(crosses: dict[str, Any], n: int) -> list[tuple[str, int]]:
    """The n (herd, member) pairs that pushed the agent lowest in its crosses."""
    scored = [(r, h["source"], i) for h in crosses["herds"] for i, r in enumerate(h["members"])]
    return [(src, i) for _, src, i in sorted(scored)[:n]]


def _starts(runs: Runs, crosses: dict[str, Any] | None, n: int) -> list[tuple[str, int]]:
    """The n strongest members, their herds named by checkpoint path again."""
    assert crosses is not None
    paths = {v: k for k, v in runs.labels().items()}
    return [(paths[s], m) for s, m in strongest_members(crosses, n)]


def do_crosses(runs: Runs, envs: list[str], out: Path) -> None:
    from worker.rl.worst_case import cross_herds

    def compute(agent: dict[str, Any], _: dict[str, Any] | None) -> dict[str, Any]:
        herds = [runs.path(h) for h in runs.herds(agent["env_id"])]
        return cross_herds(runs.path(agent), herds, BASE_SPEC)

    _run_units(runs, envs, out, "crosses", compute, needs_crosses=False)
    extend_crosses(runs, envs, out)


def extend_crosses(runs: Runs, envs: list[str], out: Path) -> None:
    """Herds restored after an agent's crosses were written (a replacement trained in a
    later sitting): only those are run, appended to its file and named in `added_later`.
    A herd's record does not depend on the others listed with it (the evaluator seeds each
    test alike; tests/unit/test_worst_case.py), so the file equals one run over all."""
    from worker.rl.worst_case import cross_herds

    labels = runs.labels()
    for agent, file in _units(runs, envs, out, "crosses"):
        if not file.is_file():
            continue
        data = json.loads(file.read_text())
        have = {h["source"] for h in data["herds"]}
        missing = [runs.path(h) for h in runs.herds(agent["env_id"])]
        missing = [p for p in missing if labels[p] not in have]
        if not missing or not _lock(file):
            continue
        t = time.perf_counter()
        more = cross_herds(runs.path(agent), missing, BASE_SPEC)
        data["herds"] += more["herds"]
        data["added_later"] = sorted({*data.get("added_later", []), *(labels[p] for p in missing)})
        data["wall_time_s"] += time.perf_counter() - t
        _write(file, data, labels)
        print(f"crosses {agent['env_id']} {agent['run']}: +{len(missing)} herds", flush=True)


def do_warm(runs: Runs, envs: list[str], out: Path) -> None:
    from worker.rl.worst_case import warm_attack

    def compute(agent: dict[str, Any], crosses: dict[str, Any] | None) -> dict[str, Any]:
        return warm_attack(runs.path(agent), _starts(runs, crosses, WARM_STARTS), WARM_SPEC)

    _run_units(runs, envs, out, "warm", compute)


def do_sweep(runs: Runs, envs: list[str], out: Path) -> None:
    from worker.rl.evaluation import evaluate_checkpoint

    labels = runs.labels()
    for env in envs:
        for agent in [a for a in runs.agents(env) if a["run"].startswith("none-")]:
            for force in FORCES:
                file = out / "sweep" / env / f"{agent['run']}-{force:g}N.json"
                if not _claim(file):
                    continue
                tmp = runs.store / "sweep-outputs" / f"{env}-{agent['run']}-{force:g}N"
                t = time.perf_counter()
                spec = {**SWEEP_SPEC, "force_bound": force}
                data = evaluate_checkpoint(runs.path(agent), spec, str(tmp))
                for name in ("config", "files"):
                    data.pop(name, None)
                data["wall_time_s"] = time.perf_counter() - t
                data["agent_status"] = agent["status"]
                _write(file, data, labels)
                print(f"sweep {env} {agent['run']} {force:g} N: {data['wall_time_s']:.0f} s")


def do_herd_sweep(runs: Runs, envs: list[str], out: Path) -> None:
    from worker.rl.worst_case import herd_sweep

    def compute(agent: dict[str, Any], crosses: dict[str, Any] | None) -> dict[str, Any]:
        starts = _starts(runs, crosses, HERD_MEMBERS)
        return herd_sweep(runs.path(agent), starts, list(HERD_FORCES), BASE_SPEC)

    _run_units(runs, envs, out, "herd-sweep", compute, baseline_only=True)


RESCORE_MEMBERS = 3
RESCORE_SPEC: dict[str, Any] = {**BASE_SPEC, "seed": 1, "episodes": 10}
"""Held-out episodes (seed 1, not the crosses' seed 0) for the strongest members: a minimum
over many noisy means is biased low by the selection; a re-score on new episodes is not."""


def do_rescore(runs: Runs, envs: list[str], out: Path) -> None:
    from worker.rl.checkpoint import load_checkpoint
    from worker.rl.worst_case import herd_sweep

    def compute(agent: dict[str, Any], crosses: dict[str, Any] | None) -> dict[str, Any]:
        config = load_checkpoint(runs.path(agent))["config"]
        bound = config.max_force * config.adv_fraction
        starts = _starts(runs, crosses, RESCORE_MEMBERS)
        return herd_sweep(runs.path(agent), starts, [bound], RESCORE_SPEC)

    _run_units(runs, envs, out, "rescore", compute)


COMMANDS: dict[str, Callable[[Runs, list[str], Path], None]] = {
    "rescore": do_rescore,
    "crosses": do_crosses,
    "herd-sweep": do_herd_sweep,
    "warm": do_warm,
    "sweep": do_sweep,
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", choices=[*COMMANDS, "report"])
    p.add_argument("--study", default="paper-table1")
    p.add_argument(
        "--store",
        default=str(ROOT.parent / "rolah-checkpoints"),
        help="where benchmarks/restore_checkpoints.py put the checkpoints",
    )
    p.add_argument("--envs", default="Hopper-v5,Walker2d-v5,HalfCheetah-v5", metavar="E,...")
    p.add_argument("--results", default=None, help="default docs/reproduction/STUDY-worst-case")
    args = p.parse_args(argv)
    out = Path(args.results or ROOT / "docs" / "reproduction" / f"{args.study}-worst-case")
    if args.command == "report":
        from benchmarks.worst_case_page import write_page

        print(f"wrote {write_page(ROOT / 'docs' / 'reproduction' / args.study, out)}")
        return 0
    runs = Runs(Path(args.store) / args.study)
    COMMANDS[args.command](runs, args.envs.split(","), out)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
