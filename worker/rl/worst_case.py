"""An agent's worst case: the minimum over every adversary tried against it.

Entry points: `cross_herds` (the agent against every member of many runs' herds),
`warm_attack` (attackers warm-started from trained adversaries, trained on against the
frozen agent), `herd_sweep` (herd members at other force bounds), `worst_case` (the
minimum over everything tried, with the adversary that reached it), `held_out_worst_case`
(the same with the strongest members re-scored on new episodes) and `chosen_force`
(where a retention(F) curve reaches a share). See docs/evaluation.md, "The worst case".
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from worker.rl.checkpoint import Agent, load_agent, load_checkpoint, load_herd
from worker.rl.config import TrainConfig
from worker.rl.eval_spec import EvalSpec
from worker.rl.evaluation import herd_test, renormalized
from worker.rl.evaluator import (
    Evaluator,
    Normalization,
    Progress,
    make_normalization,
    score_adversaries,
    summarize,
)
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
from worker.rl.stats import Interval
from worker.rl.trajectories import NO_ADVERSARY, RANDOM_ADVERSARY
from worker.rl.worst_adversary import StopRule, run_worst_adversary


def foreign_herd(path: str, agent: Agent) -> tuple[list[GaussianMLPPolicy], TrainConfig]:
    """The herd of the run at `path`, re-expressed to read `agent`'s normalized inputs."""
    archive = load_checkpoint(path)
    other: TrainConfig = archive["config"]
    if other.env_id != agent.config.env_id:
        raise ValueError(f"{path}: herd of {other.env_id}, agent of {agent.config.env_id}")
    herd = load_herd(path)
    src = RunningNormalizer(agent.policy.obs_dim)
    src.load_state_dict(archive["normalizer"])
    return [renormalized(p, src, agent.normalizer) for p in herd], other


def _open(
    agent_path: str, spec: dict[str, Any]
) -> tuple[Evaluator, Agent, Normalization, dict[str, Any]]:
    """An evaluator of the agent and its undisturbed result (the retention's denominator)."""
    agent = load_agent(agent_path)
    ev = Evaluator(agent, EvalSpec.from_dict(spec))
    none = ev.episodes(np.full(ev.spec.episodes, NO_ADVERSARY))
    norm = make_normalization(ev.spec.normalization, ev.config.env_id, float(none.mean()))
    return ev, agent, norm, summarize(none, norm)


def cross_herds(agent_path: str, herd_paths: list[str], spec: dict[str, Any]) -> dict[str, Any]:
    """The agent against every member of each run's herd (the agent's own run included if
    listed); per herd the `herd_test` record, with `retention` = worst member's return over
    the agent's undisturbed return."""
    ev, agent, norm, none = _open(agent_path, spec)
    try:
        herds = []
        for path in herd_paths:
            t = time.perf_counter()
            if path == agent_path:
                herd, source = load_herd(path), ev.config
            else:
                herd, source = foreign_herd(path, agent)
            rec = herd_test(ev, herd, source, norm)
            rec["retention"] = rec["worst_return"] / none["mean"]
            herds.append({**rec, "source": path, "wall_time_s": time.perf_counter() - t})
    finally:
        ev.close()
    return {"checkpoint": agent_path, "none": none, "herds": herds, "spec": ev.spec.to_dict()}


def warm_attack(
    agent_path: str, starts: list[tuple[str, int]], spec: dict[str, Any]
) -> dict[str, Any]:
    """Attackers warm-started from herd members (`starts`: (checkpoint, member) pairs),
    trained on -r against the frozen agent under the spec's stop rule (a plateau of the
    smoothed curve, or the budget), then scored as the worst adversary is. `start_returns`
    are the same members scored before any training."""
    ev, agent, norm, none = _open(agent_path, {**spec, "worst_adversary_seeds": len(starts)})
    try:
        policies = []
        for path, member in starts:
            herd = load_herd(path) if path == agent_path else foreign_herd(path, agent)[0]
            policies.append(herd[member])
        before = score_adversaries(
            ev, ev.pack(policies), len(policies), mode=ev.spec.adversary_action
        )
        t = time.perf_counter()
        rule = StopRule.from_spec(ev.spec)
        result = run_worst_adversary(ev, norm, Progress(1.0, None), 1.0, rule, start=policies)
        result["wall_time_s"] = time.perf_counter() - t
    finally:
        ev.close()
    result["starts"] = [{"source": p, "member": m} for p, m in starts]
    result["start_returns"] = before["returns"]
    result["retention"] = result["worst_return"] / none["mean"]
    return {"checkpoint": agent_path, "none": none, "warm": result, "spec": ev.spec.to_dict()}


def herd_sweep(
    agent_path: str, starts: list[tuple[str, int]], forces: list[float], spec: dict[str, Any]
) -> dict[str, Any]:
    """The agent against the given herd members (`starts`: (checkpoint, member) pairs) and a
    uniformly random adversary, with the force bound set to each of `forces`: a member's
    policy is unchanged, its action in [-1, 1] scaled to +-F per axis on the same bodies."""
    agent = load_agent(agent_path)
    policies = []
    for path, member in starts:
        herd = load_herd(path) if path == agent_path else foreign_herd(path, agent)[0]
        policies.append(herd[member])
    points, none = [], None
    for force in forces:
        ev = Evaluator(agent, EvalSpec.from_dict({**spec, "force_bound": force}))
        try:
            if none is None:
                returns = ev.episodes(np.full(ev.spec.episodes, NO_ADVERSARY))
                norm = make_normalization("nominal", agent.config.env_id, float(returns.mean()))
                none = summarize(returns, norm)
            scores = score_adversaries(
                ev, ev.pack(policies), len(policies), mode=ev.spec.adversary_action
            )
            random = ev.episodes(np.full(ev.spec.episodes, RANDOM_ADVERSARY))
        finally:
            ev.close()
        members = np.asarray(scores["returns"])
        points.append(
            {
                "force_bound": force,
                "members": members.tolist(),
                "scored_with": scores["scored_with"],
                "worst_member": int(np.argmin(members)),
                "worst_return": float(members.min()),
                "random_returns": random.tolist(),
            }
        )
    assert none is not None
    starts_out = [{"source": p, "member": m} for p, m in starts]
    return {"checkpoint": agent_path, "none": none, "starts": starts_out, "points": points}


def worst_case(
    undisturbed: float,
    fresh: dict[str, Any] | None,
    crosses: dict[str, Any] | None,
    warm: dict[str, Any] | None,
    labels: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The lowest return any adversary tried reached, and which: every fresh attacker seed
    (an evaluation's worst_adversary), every herd member (`cross_herds`), every warm-started
    attacker before and after its training (`warm_attack`). `labels` names checkpoints."""
    labels = labels or {}
    tried: list[tuple[float, str]] = []
    if fresh is not None:
        tried += [
            (float(r), f"fresh attacker seed {s}")
            for s, r in zip(fresh["seeds"], fresh["seed_returns"], strict=True)
        ]
    for herd in (crosses or {}).get("herds", []):
        name = labels.get(herd["source"], herd["source"])
        tried += [(float(r), f"{name} member {i}") for i, r in enumerate(herd["members"])]
    if warm is not None:
        w = warm["warm"]
        for k, start in enumerate(w["starts"]):
            name = f"{labels.get(start['source'], start['source'])} member {start['member']}"
            tried.append((float(w["start_returns"][k]), name))
            tried.append((float(w["seed_returns"][k]), f"warm-started from {name}"))
    if not tried:
        raise ValueError("nothing tried")
    value, by = min(tried)
    return {
        "return": value,
        "by": by,
        "retention": value / undisturbed,
        "undisturbed": undisturbed,
        "n_tried": len(tried),
    }


def held_out_worst_case(
    undisturbed: float,
    fresh: dict[str, Any] | None,
    rescore: dict[str, Any],
    warm: dict[str, Any] | None,
    labels: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The worst case's retention with the herd's selection corrected: a minimum over many
    noisy means is biased low, so the strongest members (chosen on the crosses' episodes)
    count at their re-score on held-out episodes (`rescore`: a `herd_sweep` at the run's
    bound, over its own undisturbed return there), beside the fresh attackers' lowest seed
    and each warm-started attacker's final score (one evaluation each, not re-scored)."""
    labels = labels or {}
    point, u = rescore["points"][0], float(rescore["none"]["mean"])
    tried = [
        (float(r) / u, f"{labels.get(s['source'], s['source'])} member {s['member']}, re-scored")
        for s, r in zip(rescore["starts"], point["members"], strict=True)
    ]
    if fresh is not None:
        s = int(np.argmin(fresh["seed_returns"]))
        tried.append(
            (
                float(fresh["seed_returns"][s]) / undisturbed,
                f"fresh attacker seed {fresh['seeds'][s]}",
            )
        )
    if warm is not None:
        w = warm["warm"]
        for k, start in enumerate(w["starts"]):
            name = f"{labels.get(start['source'], start['source'])} member {start['member']}"
            tried.append((float(w["seed_returns"][k]) / undisturbed, f"warm-started from {name}"))
    retention, by = min(tried)
    return {"retention": retention, "by": by}


def crossing(forces: list[float], values: list[float], target: float) -> float | None:
    """The force (log-linear interpolation) where `values` first falls to `target`; None if
    it never does within the sweep, 0.0 if it is already below at the first force."""
    if values[0] <= target:
        return 0.0
    for (f0, v0), (f1, v1) in zip(
        zip(forces, values, strict=True), zip(forces[1:], values[1:], strict=True), strict=False
    ):
        if v1 <= target < v0:
            x = (v0 - target) / (v0 - v1)
            return float(math.exp(math.log(f0) + x * (math.log(f1) - math.log(f0))))
    return None


def chosen_force(forces: list[float], intervals: list[Interval], target: float) -> dict[str, Any]:
    """The force where the mean retention over seeds falls to `target`, and where the
    interval's bands do: the lower band reaches it first (the force's low end), the upper
    last (its high end). None: not within the forces tried; 0.0: already at the first."""
    out = {"force": crossing(forces, [i.mean for i in intervals], target)}
    if any(i.lower is None or i.upper is None for i in intervals):
        return {**out, "lower": None, "upper": None}
    lower = [float(i.lower) for i in intervals if i.lower is not None]
    upper = [float(i.upper) for i in intervals if i.upper is not None]
    return {
        **out,
        "lower": crossing(forces, lower, target),
        "upper": crossing(forces, upper, target),
    }
