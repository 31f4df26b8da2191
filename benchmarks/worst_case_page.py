"""docs/reproduction/worst-case.md and worst-case.json from benchmarks/worst_case.py's files.

`write_page(export, results)` reads the study's export (its Table 1 evaluations: the fresh
attackers) and results/{restored.json, crosses/, warm/, sweep/}, and writes
results/worst-case.json (each agent's worst case, for the reproduction page's primary
endpoints), results/*.png and docs/reproduction/worst-case.md. Deterministic: the same
files give the same bytes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.force_sweep_page import figures, sweep_table

ROOT = Path(__file__).resolve().parent.parent
ENVS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
METHODS = ("none", "rarl", "rap", "rolah", "rolah-all")
NAMES = {
    "none": "baseline",
    "rarl": "RARL",
    "rap": "RAP",
    "rolah": "ROLAH",
    "rolah-all": "ROLAH-all",
}


def _load(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _run_key(run: str) -> tuple[int, int, str]:
    base = run.removesuffix(".replacement")
    method, seed = base.rsplit("-seed", 1)
    return METHODS.index(method), int(seed), run


def _label(run: str) -> str:
    base = run.removesuffix(".replacement")
    method, seed = base.rsplit("-seed", 1)
    mark = " (retrained)" if run.endswith(".replacement") else ""
    return f"{NAMES[method]} {seed}{mark}"


def _short(source: str) -> str:
    return _label(source.split("/", 1)[1])


class Data:
    """Every file the page reads, per env and run."""

    def __init__(self, export: Path, results: Path) -> None:
        self.export, self.results = export, results
        self.restored = json.loads((results / "restored.json").read_text())
        self.crosses = self._kind("crosses")
        self.warm = self._kind("warm")
        self.herd_sweep = self._kind("herd-sweep")
        self._fresh: dict[tuple[str, str], dict[str, Any] | None] = {}
        self.rescore = self._kind("rescore")
        self.sweep: dict[str, dict[str, dict[float, dict[str, Any]]]] = {}
        for file in sorted((results / "sweep").glob("*/*N.json")):
            run, force = file.stem.rsplit("-", 1)
            env = file.parent.name
            self.sweep.setdefault(env, {}).setdefault(run, {})[float(force[:-1])] = json.loads(
                file.read_text()
            )

    def _kind(self, kind: str) -> dict[str, dict[str, dict[str, Any]]]:
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for file in sorted((self.results / kind).glob("*/*.json")):
            out.setdefault(file.parent.name, {})[file.stem] = json.loads(file.read_text())
        return out

    def fresh(self, env: str, run: str) -> dict[str, Any] | None:
        """Table 1's fresh attackers against this agent (none for a retrained agent)."""
        if (env, run) not in self._fresh:
            res = _load(self.export / "evaluations" / env / run / "results.json")
            self._fresh[env, run] = (
                None if res is None else res["disturbances"].get("worst_adversary")
            )
        return self._fresh[env, run]

    def agents(self, env: str) -> list[str]:
        return sorted(self.crosses.get(env, {}), key=_run_key)


def agent_worst_case(data: Data, env: str, run: str) -> dict[str, Any]:
    """The lowest return any adversary tried reached against the agent, and which."""
    from worker.rl.worst_case import held_out_worst_case, worst_case

    crosses = data.crosses[env][run]
    warm = data.warm.get(env, {}).get(run)
    rescore = data.rescore.get(env, {}).get(run)
    undisturbed = float(crosses["none"]["mean"])
    labels = {h["source"]: _short(h["source"]) for h in crosses["herds"]}
    fresh = data.fresh(env, run)
    w = worst_case(undisturbed, fresh, crosses, warm, labels)
    held = (
        None if rescore is None else held_out_worst_case(undisturbed, fresh, rescore, warm, labels)
    )
    method, seed = run.removesuffix(".replacement").rsplit("-seed", 1)
    herd_min = min(min(h["members"]) for h in crosses["herds"])
    return {
        "env_id": env,
        "method": method,
        "seed": int(seed),
        "run": run,
        "agent_status": crosses["agent_status"],
        "undisturbed": undisturbed,
        "worst_return": w["return"],
        "selected_retention": w["retention"],
        "selected_by": w["by"],
        "retention": None if held is None else held["retention"],
        "by": None if held is None else held["by"],
        "n_tried": w["n_tried"],
        "lowest_herd_return": herd_min,
        "complete": warm is not None and held is not None,
    }


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def cross_matrix(data: Data, env: str) -> list[str]:
    """Rows: agents; columns: herds; cells: retention against the herd's worst member."""
    agents = data.agents(env)
    if not agents:
        return ["No crosses yet.", ""]
    herds = sorted(
        (h["source"] for h in data.crosses[env][agents[0]]["herds"]),
        key=lambda source: _run_key(source.split("/", 1)[1]),
    )
    head = ["agent \\ herd", *[_short(h) for h in herds]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run in agents:
        by = {h["source"]: h for h in data.crosses[env][run]["herds"]}
        cells = []
        for h in herds:
            cell = _fmt(by[h]["retention"]) if h in by else "-"
            cells.append(f"**{cell}**" if h.endswith("/" + run) else cell)
        lines.append(f"| {_label(run)} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _rise(warm: dict[str, Any]) -> tuple[float, list[str]]:
    """The largest rise of a warm attacker's smoothed curve (the agent's return under it)
    over its last `patience` iterations, as a share of the curve's start: about 0, flat at
    its stop; positive, the attacker weakened as it trained on; and each stop reason."""
    w = warm["warm"]
    patience = int(w["stop_rule"]["patience"])
    rises = []
    for curve in w["smoothed_curves"]:
        c = np.asarray(curve)
        if c.size > patience:
            rises.append(float((c[-1] - c[-1 - patience]) / max(abs(c[0]), 1e-9)))
    return (max(rises) if rises else float("nan")), list(w["stopped"])


def worst_case_table(data: Data, env: str, cases: list[dict[str, Any]]) -> list[str]:
    head = [
        "agent",
        "undisturbed (normalized)",
        "fresh attackers (Table 1)",
        "lowest herd member",
        "warm-started attackers",
        "worst case (as found)",
        "reached by",
        "worst case, held-out",
        "reached by (held-out)",
        "warm: iterations, stop, rise of its return over the last patience (+: it weakened)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for case in cases:
        run = case["run"]
        crosses = data.crosses[env][run]
        u = case["undisturbed"]
        fresh = data.fresh(env, run)
        fresh_r = None if fresh is None else fresh["worst_return"] / u
        warm = data.warm.get(env, {}).get(run)
        warm_r, note = None, "pending"
        if warm is not None:
            warm_r = warm["warm"]["worst_return"] / u
            rise, stops = _rise(warm)
            its = "/".join(str(i) for i in warm["warm"]["iterations"])
            note = f"{its}, {'/'.join(stops)}, {rise * 100:+.1f} %"
        lines.append(
            f"| {_label(run)} | {_fmt(crosses['none']['normalized_mean'])} | "
            f"{_fmt(fresh_r, 3)} | {_fmt(case['lowest_herd_return'] / u, 3)} | "
            f"{_fmt(warm_r, 3)} | {_fmt(case['selected_retention'], 3)} | "
            f"{case['selected_by']} | **{_fmt(case['retention'], 3)}** | "
            f"{case['by'] or 'pending'} | {note} |"
        )
    return [*lines, ""]


def restored_table(data: Data) -> list[str]:
    lines = ["| env | run | status | in the history |", "|---|---|---|---|"]
    for r in sorted(data.restored, key=lambda r: (ENVS.index(r["env_id"]), _run_key(r["run"]))):
        where = r["commit"][:10] if "commit" in r else "-"
        lines.append(f"| {r['env_id']} | {r['run']} | {r['status']} | {where} |")
    return [*lines, ""]


INTRO = (Path(__file__).parent / "worst_case_intro.md").read_text()


def lost_agents(data: Data) -> list[dict[str, Any]]:
    """Table 1's agents with no checkpoint in the history and no retrained replacement: in
    worst-case.json as "lost", so a test leaves them out and says so."""
    usable = {
        (r["env_id"], r["run"]) for r in data.restored if r["status"] in ("verified", "replacement")
    }
    out = []
    for r in data.restored:
        run = r["run"]
        if run.endswith(".replacement") or r["status"] in ("verified", "replacement"):
            continue
        if (r["env_id"], f"{run}.replacement") in usable:
            continue
        method, seed = run.rsplit("-seed", 1)
        out.append(
            {
                "env_id": r["env_id"],
                "method": method,
                "seed": int(seed),
                "run": run,
                "agent_status": "lost",
                "retention": None,
                "complete": False,
                "why": f"no verified checkpoint in the history ({r['status']})",
            }
        )
    return out


HELD_OUT_NOTE = (
    "The worst case *as found* is the lowest of some 130 noisy 5-episode means, so it is "
    "biased low by that selection. The *held-out* worst case (bold; the primary endpoints' "
    "measure) re-scores the agent's three strongest herd members on 10 new episodes "
    "(evaluation seed 1, over the undisturbed return on those episodes) and takes the "
    "lowest of those, of Table 1's strongest fresh attacker seed and of the warm-started "
    "attackers' final scores (these two are not re-scored)."
)


def build_page(data: Data) -> tuple[str, dict[str, Any]]:
    """The page's Markdown and worst-case.json's content, from the files alone."""
    results = data.results
    out = [INTRO, "## Restored checkpoints", "", *restored_table(data)]
    cases: list[dict[str, Any]] = []
    for env in ENVS:
        env_cases = [agent_worst_case(data, env, run) for run in data.agents(env)]
        cases += env_cases
        out += [
            f"## {env}",
            "",
            "### Every agent against every herd",
            "",
            "Retention against each herd's strongest member (its own run's herd in bold). "
            "Rows: agents; columns: herds.",
            "",
            *cross_matrix(data, env),
            "### The worst case of each agent",
            "",
            *worst_case_table(data, env, env_cases),
        ]
        held = sum(c["worst_return"] <= c["lowest_herd_return"] for c in env_cases)
        out += [HELD_OUT_NOTE, ""]
        out += [
            f"The worst case is at most the lowest return any herd reached for {held} of "
            f"{len(env_cases)} agents (by construction: the herds are among what is tried).",
            "",
        ]
        out += [
            "### How strong the push must be: the baseline's retention(F)",
            "",
            *sweep_table(env, data.herd_sweep.get(env, {}), data.sweep.get(env, {})),
        ]
    for f in ("force-sweep.png", "warm-attackers.png"):
        out += [f"![{f}]({results.name}/{f})", ""]
    doc = {"format": "rolah-worst-case", "version": 1, "agents": cases + lost_agents(data)}
    return "\n".join(out).rstrip() + "\n", doc


def write_page(export: Path, results: Path) -> Path:
    """docs/reproduction/worst-case.md (beside `results`), worst-case.json and the figures."""
    data = Data(export, results)
    text, doc = build_page(data)
    page = results.parent / "worst-case.md"
    page.write_text(text)
    (results / "worst-case.json").write_text(json.dumps(doc, indent=1) + "\n")
    figures(data.herd_sweep, data.sweep, data.warm, results)
    return page
