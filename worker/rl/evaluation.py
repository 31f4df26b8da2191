"""The robustness evaluation suite (Section 4 of the paper): grid, disturbances, cross-validation.

`evaluate_checkpoint(path, spec, out_dir, progress)` loads a trained agent and
runs, each as batched rollouts of the engine with the agent's mean action:

- none: the agent undisturbed, nominal physics;
- action_noise: Gaussian noise of std `noise` added to the agent's actions;
- random_adversary: forces drawn uniformly in [-bound, bound] each step;
- worst_adversary: fresh adversaries trained against the frozen agent
  (`worst_adversary.py`), one per seed, all seeds in one collection, each
  until its curve stops falling; scored with the lower of mean and sampled
  action;
- own_herd: every member of the checkpoint's own herd (self-cross-validation);
- cross_herd: every member of another run's herd; the worst one counts;
- grid: mass x friction coefficients, all cells x episodes in one collection.

Every env of an evaluation draws its reset noise from (seed, episode index):
episode j of every cell and disturbance starts from the same state (common
random numbers), so a cell with coefficients 1.0 repeats the undisturbed
evaluation exactly. Every result records its normalization and reference.
`herd_gap` (the own herd's worst member minus the strongest fresh adversary)
is Theorem 1's approximation error, measured.
docs/evaluation.md defines each number.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from worker.rl.checkpoint import Agent, load_agent, load_checkpoint, load_herd
from worker.rl.config import TrainConfig
from worker.rl.envs import ENV_SPECS, Physics
from worker.rl.eval_spec import EvalSpec, Grid, SpecError
from worker.rl.evaluator import (
    Evaluator,
    Normalization,
    Progress,
    ProgressFn,
    make_normalization,
    score_adversaries,
    summarize,
)
from worker.rl.jsonsafe import json_safe
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
from worker.rl.outside_policy import OutsideAgent, OutsidePolicy
from worker.rl.rollout import RolloutEngine
from worker.rl.trajectories import NO_ADVERSARY, RANDOM_ADVERSARY
from worker.rl.worst_adversary import StopRule, run_worst_adversary

FORMAT = "rolah-evaluation"
VERSION = 1
WORST_ADVERSARY_FILE = "worst_adversary.pt"
"""The strongest fresh adversary, beside results.json (worker/rl/adversary_archive.py)."""


def grid_physics(grid: Grid, episodes: int) -> list[Physics]:
    """Each cell's Physics, repeated for its episodes, cells row-major over (friction, mass)."""
    cells = [
        Physics(mass_coef=m, mass_body=grid.mass_body, friction_coef=f) for m, f in grid.cells()
    ]
    return [p for p in cells for _ in range(episodes)]


def run_grid(ev: Evaluator, grid: Grid, norm: Normalization) -> dict[str, Any]:
    """All cells x episodes as one collection (n_episodes=1 per env)."""
    physics = grid_physics(grid, ev.spec.episodes)
    returns = ev.per_group(ev.episodes(np.full(len(physics), NO_ADVERSARY), physics=physics))
    mean = returns.mean(axis=1).reshape(grid.shape)
    normalized = [[norm.apply(v) for v in row] for row in mean.tolist()]
    return {
        **grid.to_dict(),
        "episodes": ev.spec.episodes,
        "layout": "returns[i][j]: friction[i] (rows, y), mass[j] (columns, x)",
        "returns": mean.tolist(),
        "std": returns.std(axis=1).reshape(grid.shape).tolist(),
        "normalized": normalized,
        "episode_returns": returns.reshape(*grid.shape, -1).tolist(),
        **norm.to_dict(),
    }


def renormalized(
    policy: GaussianMLPPolicy, src: RunningNormalizer, dst: RunningNormalizer
) -> GaussianMLPPolicy:
    """A copy of `policy` (trained on src-normalized inputs) that reads dst-normalized inputs.

    x_src = (obs - m_src) * s_src = x_dst * (s_src / s_dst) + (m_dst - m_src) * s_src, folded
    into the first layer; exact wherever neither normalizer clips.
    """
    import copy

    import torch

    out = copy.deepcopy(policy)
    (m_src, s_src), (m_dst, s_dst) = src.scale(), dst.scale()
    scale = torch.from_numpy((s_src / s_dst).astype(np.float32))
    shift = torch.from_numpy(((m_dst - m_src) * s_src).astype(np.float32))
    layer = out.layers[0]
    assert isinstance(layer, torch.nn.Linear)
    with torch.no_grad():
        layer.bias.add_(layer.weight @ shift)
        layer.weight.mul_(scale[None, :])
    return out


def herd_test(
    ev: Evaluator,
    herd: list[GaussianMLPPolicy],
    source: TrainConfig,
    norm: Normalization,
    herd_normalizer: RunningNormalizer | None = None,
) -> dict[str, Any]:
    """The agent against every member of a trained herd, with the herd's bodies and bound.

    Every member is scored as the worst adversary is (`score_adversaries`); the
    worst member (lowest return) is the result, `members` lists every member's. The
    herd reads observations through `herd_normalizer` (default: the agent's).
    """
    bodies = source.bodies
    bound = source.max_force * source.adv_fraction
    same = bodies == ev.bodies and bound == ev.force_bound
    engine = ev.engine if same else RolloutEngine(source.env_id, bodies, bound, ev.spec.num_procs)
    try:
        weights = ev.pack(herd, herd_normalizer)
        scores = score_adversaries(ev, weights, len(herd), engine, ev.spec.adversary_action)
    finally:
        if not same:
            engine.close()
    members = np.asarray(scores["returns"])
    worst = int(np.argmin(members))
    return {
        **summarize(scores["episode_returns"][worst], norm),
        "source_method": source.method,
        "source_seed": source.seed,
        "herd_size": len(herd),
        "members": members.tolist(),
        "worst_member": worst,
        "worst_return": float(members[worst]),
        "scored_with": scores["scored_with"],
        "scoring": scores["scoring"],
        "deterministic_members": scores["deterministic_returns"],
        "stochastic_members": scores["stochastic_returns"],
        "force_bound": bound,
        "bodies": list(bodies),
    }


def run_cross_herd(ev: Evaluator, path: str, norm: Normalization) -> dict[str, Any]:
    """The agent against every member of another run's herd; the worst member is the result."""
    archive = load_checkpoint(path)
    other = archive["config"]
    if other.env_id != ev.config.env_id:
        raise SpecError("cross_herd", f"herd of {other.env_id}, agent of {ev.config.env_id}")
    herd = load_herd(path)
    if not herd:
        raise SpecError("cross_herd", f"{path}: the run ({other.method}) has no herd")
    src = RunningNormalizer(herd[0].obs_dim)
    src.load_state_dict(archive["normalizer"])
    if ev.outside:  # the agent reads raw observations: the herd keeps its own normalizer
        return {**herd_test(ev, herd, other, norm, herd_normalizer=src), "source": path}
    herd = [renormalized(p, src, ev.agent.normalizer) for p in herd]
    return {**herd_test(ev, herd, other, norm), "source": path}


def run_own_herd(ev: Evaluator, path: str, norm: Normalization) -> dict[str, Any]:
    """Self-cross-validation: the agent against every member of its own run's herd.

    The herd trained against this agent with this normalizer (the checkpoint's),
    so no re-expression is needed; the appendix's "ROLAH-all cannot survive its
    own adversary" is this test.
    """
    herd = load_herd(path)
    return {**herd_test(ev, herd, ev.config, norm), "source": path, "self": True}


def herd_gap(
    own: dict[str, Any] | None, worst: dict[str, Any] | None, norm: Normalization
) -> dict[str, Any]:
    """min_i R(theta, phi_i of the run's herd) minus the worst fresh adversary's return.

    The empirical counterpart of Theorem 1's approximation error R(theta, phi-hat) -
    R(theta, phi*): phi* is approximated by the strongest of the freshly trained
    seeds. Both sides are scored alike (same episodes, initial states and scoring).
    Positive: the fresh adversary found a stronger push than any herd member; negative:
    the herd holds a stronger adversary than the fresh training found. None (with a
    reason) where a side is missing or the two faced different bodies or bounds.
    """
    base: dict[str, Any] = {
        "definition": "min_i R(theta, phi_i of the run's own herd) - min_s R(theta, "
        "worst-adversary seed s)",
        "value": None,
        "normalized": None,
        **norm.to_dict(),
    }
    if own is None or worst is None:
        missing = [n for n, r in (("own_herd", own), ("worst_adversary", worst)) if r is None]
        return {**base, "reason": f"needs the {' and '.join(missing)} test"}
    if own["force_bound"] != worst["force_bound"] or own["bodies"] != worst["bodies"]:
        return {
            **base,
            "reason": f"the herd pushed {own['bodies']} at {own['force_bound']}, the worst "
            f"adversary {worst['bodies']} at {worst['force_bound']}",
        }
    value = float(own["worst_return"] - worst["worst_return"])
    return {
        **base,
        "value": value,
        "normalized": norm.apply(value),
        "own_herd_min": own["worst_return"],
        "own_worst_member": own["worst_member"],
        "herd_size": own["herd_size"],
        "worst_adversary_min": worst["worst_return"],
        "worst_seed": worst["worst_seed"],
        "seeds": len(worst["seed_returns"]),
        "gap_to_seed_mean": float(own["worst_return"] - worst["mean"]),
        "episodes": len(own["returns"]),
        "scoring": own["scoring"],
        "force_bound": own["force_bound"],
        "bodies": own["bodies"],
    }


def _plan_units(ev: Evaluator, herd_size: int) -> dict[str, float]:
    """Work per stage in env steps (an episode counts as a full horizon)."""
    s, per_eval = ev.spec, ev.spec.episodes * ev.horizon
    batch = s.worst_adversary_batch_size or ev.config.adversary_batch_size
    units = {"none": per_eval, "action_noise": per_eval if s.noise > 0 else 0.0}
    units["random_adversary"] = per_eval if s.random_adversary else 0.0
    scoring = 1 if s.adversary_action != "lower" else 2
    n_seeds = s.worst_adversary_seeds
    units["worst_adversary"] = n_seeds * (s.worst_adversary_iterations * batch + scoring * per_eval)
    units["own_herd"] = herd_size * scoring * per_eval
    units["cross_herd"] = 10 * scoring * per_eval if s.cross_herd else 0.0
    units["grid"] = s.grid.n_cells * per_eval if s.grid is not None else 0.0
    return units


def _noise_stage(ev: Evaluator, norm: Normalization) -> dict[str, Any]:
    noise = ev.spec.noise
    returns = ev.episodes(np.full(ev.spec.episodes, NO_ADVERSARY), action_noise=noise)
    return {**summarize(returns, norm), "noise_std": noise}


def _random_stage(ev: Evaluator, norm: Normalization) -> dict[str, Any]:
    returns = ev.episodes(np.full(ev.spec.episodes, RANDOM_ADVERSARY))
    return {**summarize(returns, norm), "force_bound": ev.force_bound}


def _stages(
    ev: Evaluator,
    path: str,
    norm: Normalization,
    progress: Progress,
    units: dict[str, float],
    out_dir: str | None = None,
):
    s = ev.spec
    stages: list[tuple[str, Callable[[], dict[str, Any]]]] = []
    if s.noise > 0:
        stages.append(("action_noise", lambda: _noise_stage(ev, norm)))
    if s.random_adversary:
        stages.append(("random_adversary", lambda: _random_stage(ev, norm)))
    if s.worst_adversary_seeds > 0:
        share, rule = units["worst_adversary"], StopRule.from_spec(s)
        save = None if out_dir is None else os.path.join(out_dir, WORST_ADVERSARY_FILE)
        stages.append(
            ("worst_adversary", lambda: run_worst_adversary(ev, norm, progress, share, rule, save))
        )
    if units["own_herd"] > 0:
        stages.append(("own_herd", lambda: run_own_herd(ev, path, norm)))
    if s.cross_herd:
        stages.append(("cross_herd", lambda: run_cross_herd(ev, str(s.cross_herd), norm)))
    return stages


def run_all(
    ev: Evaluator,
    path: str,
    progress: Progress,
    units: dict[str, float],
    out_dir: str | None = None,
) -> dict[str, Any]:
    """Every stage the spec asks for, in order; returns the results dict (without files).
    With `out_dir`, the worst adversary is saved there (WORST_ADVERSARY_FILE)."""
    s, timing = ev.spec, {}
    t = time.perf_counter()
    none = ev.episodes(np.full(s.episodes, NO_ADVERSARY))
    norm = make_normalization(s.normalization, ev.config.env_id, float(none.mean()))
    disturbances: dict[str, Any] = {"none": summarize(none, norm)}
    timing["none"] = time.perf_counter() - t
    progress.report(f"undisturbed return {none.mean():.1f}", units["none"])
    for name, stage in _stages(ev, path, norm, progress, units, out_dir):
        progress.report(f"{name} ...")
        t = time.perf_counter()
        disturbances[name] = stage()
        timing[name] = time.perf_counter() - t
        # the worst-adversary stage reports its own units as it trains
        progress.report(f"{name} done", 0.0 if name == "worst_adversary" else units[name])
    grid = None
    if s.grid is not None:
        progress.report(f"grid: {s.grid.n_cells} cells x {s.episodes} episodes, one batch")
        t = time.perf_counter()
        grid = run_grid(ev, s.grid, norm)
        timing["grid"] = time.perf_counter() - t
        progress.report("grid done", units["grid"])
    add_retention(disturbances)
    gap = herd_gap(disturbances.get("own_herd"), disturbances.get("worst_adversary"), norm)
    return {
        "normalization": norm.to_dict(),
        "disturbances": disturbances,
        "herd_gap": gap,
        "grid": grid,
        "timing_s": timing,
    }


def add_retention(disturbances: dict[str, Any]) -> None:
    """Each disturbance record's `retention`: its mean return over the same evaluation's
    undisturbed mean (scale-free, so any normalization's results compare); a herd test's is
    its worst member's, the worst adversary's that of its mean over adversary seeds (and
    `worst_retention`, of its lowest seed). None where the undisturbed mean is not positive."""
    undisturbed = float(disturbances["none"]["mean"])
    for name, record in disturbances.items():
        if name == "none":
            continue
        record["retention"] = record["mean"] / undisturbed if undisturbed > 0 else None
        if name == "worst_adversary" and record.get("worst_return") is not None:
            worst = record["worst_return"] / undisturbed if undisturbed > 0 else None
            record["worst_retention"] = worst


def _identity(path: str, agent: Agent | OutsideAgent) -> dict[str, Any]:
    """What was evaluated: the checkpoint's run, or the outside policy (`policy`)."""
    if isinstance(agent, OutsideAgent):
        return {
            "checkpoint": None,
            "policy": {"path": os.path.abspath(path), **agent.policy.describe()},
            "env_id": agent.policy.env_id,
            "method": agent.policy.format,
            "optimizer": "outside",
            "train_seed": None,
            "iteration": None,
            "config": None,
            "adversary": None,
        }
    c = agent.config
    return {
        "checkpoint": os.path.abspath(path),
        "env_id": c.env_id,
        "method": c.method,
        "optimizer": c.optimizer,
        "train_seed": c.seed,
        "iteration": agent.iteration,
        "config": c.to_dict(),
        "adversary": c.adversary_setting(),
    }


def _header(
    path: str, agent: Agent | OutsideAgent, ev: Evaluator, disturbances: dict[str, Any]
) -> dict[str, Any]:
    """What was evaluated and how. `adversary` is the run's own setting (the preset, bodies
    and bound it trained against, `TrainConfig.adversary_setting`; None for an outside
    policy); `force_bound` and `bodies` are what this evaluation's random and worst
    adversaries pushed with (the run's unless the spec's force_bound overrides it:
    `force_bound_from`); `force_bounds` is the bound each disturbance actually used (a herd
    test uses its herd's run's)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        **_identity(path, agent),
        "spec": ev.spec.to_dict(),
        "horizon": ev.horizon,
        "force_bound": ev.force_bound,
        "force_bound_from": "spec" if ev.spec.force_bound else "run",
        "force_bounds": {
            name: d["force_bound"] for name, d in disturbances.items() if "force_bound" in d
        },
        "bodies": list(ev.bodies),
        "agent_action": "mean (deterministic)",
    }


def _checked_spec(spec: dict[str, Any]) -> EvalSpec:
    s = EvalSpec.from_dict(spec)
    if s.cross_herd is not None and not os.path.isfile(s.cross_herd):
        raise SpecError("cross_herd", f"no such file: {s.cross_herd}")
    return s


def _check_mass_body(s: EvalSpec, env_id: str) -> None:
    if s.grid is not None and s.grid.mass_body is not None:
        names = ENV_SPECS[env_id].body_names
        if s.grid.mass_body not in names:
            raise SpecError(
                "grid", f"mass-body: unknown body {s.grid.mass_body!r}; one of {list(names)}"
            )


def evaluate_checkpoint(
    path: str,
    spec: dict[str, Any],
    out_dir: str,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Evaluate a checkpoint's agent as `spec` says; write results.json and the PNGs to out_dir.

    Raises SpecError (a ValueError naming the key) for a bad spec, CheckpointError for a
    file that is not a checkpoint.
    """
    s = _checked_spec(spec)
    agent = load_agent(path)
    _check_mass_body(s, agent.config.env_id)
    herd_size = len(load_checkpoint(path)["herd"]) if s.own_herd else 0
    return _evaluate(agent, s, path, herd_size, out_dir, progress)


def evaluate_policy(
    policy: OutsidePolicy,
    path: str,
    spec: dict[str, Any],
    out_dir: str,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """`evaluate_checkpoint` for an outside policy (worker/rl/outside_policy.py) loaded from
    `path`: the same tests and results, but own_herd (it has no herd) is refused."""
    s = _checked_spec(spec)
    if s.own_herd:
        raise SpecError(
            "own_herd",
            f"a {policy.format} policy has no herd of its own: set own_herd false "
            "(cross_herd takes a ROLAH checkpoint's herd)",
        )
    _check_mass_body(s, policy.env_id)
    return _evaluate(OutsideAgent.of(policy), s, path, 0, out_dir, progress)


def _evaluate(
    agent: Agent | OutsideAgent,
    s: EvalSpec,
    path: str,
    herd_size: int,
    out_dir: str,
    progress: ProgressFn | None,
) -> dict[str, Any]:
    os.makedirs(out_dir, exist_ok=True)
    start = time.perf_counter()
    ev = Evaluator(agent, s)
    try:
        units = _plan_units(ev, herd_size)
        prog = Progress(sum(units.values()), progress)
        prog.report(f"evaluating {_title_of(_identity(path, agent))}")
        body = run_all(ev, path, prog, units, out_dir)
    finally:
        ev.close()
    header = _header(path, agent, ev, body["disturbances"])
    results = {**header, **body, "wall_time_s": time.perf_counter() - start}
    results["files"] = write_outputs(results, out_dir)
    prog.report("done", prog.total)
    return results


def _title_of(results: dict[str, Any]) -> str:
    """ "Hopper-v5 rolah (iteration 4)", or for an outside policy "Hopper-v5 sb3 (outside)"."""
    at = "outside" if results.get("iteration") is None else f"iteration {results['iteration']}"
    return f"{results['env_id']} {results['method']} ({at})"


def write_outputs(results: dict[str, Any], out_dir: str) -> list[str]:
    """results.json, heatmap.png and histogram.png (with a grid), worst_adversary.png (with
    a worst-adversary test: its training curves, the scores and the herd gap)."""
    from worker.rl.eval_plots import grid_heatmap, grid_histogram, worst_adversary_plot

    files = ["results.json"]
    title = _title_of(results)
    if results.get("grid") is not None:
        grid_heatmap(results["grid"], os.path.join(out_dir, "heatmap.png"), title)
        grid_histogram(results["grid"], os.path.join(out_dir, "histogram.png"), title)
        files += ["heatmap.png", "histogram.png"]
    disturbances = results.get("disturbances", {})
    if "worst_adversary" in disturbances:
        worst_adversary_plot(
            disturbances["worst_adversary"],
            disturbances.get("own_herd"),
            results.get("herd_gap"),
            os.path.join(out_dir, "worst_adversary.png"),
            title,
        )
        files.append("worst_adversary.png")
        if disturbances["worst_adversary"].get("archive"):
            files.append(disturbances["worst_adversary"]["archive"])
    results["files"] = files
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(json_safe(results), f, indent=1)
        f.write("\n")
    return files
