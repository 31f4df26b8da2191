"""Do a trained herd's members differ, for their own agent, by more than training's noise?

    python benchmarks/herd_spread.py CHECKPOINT [CHECKPOINT ...] [--episodes N]
                                     [--window N] [--actions sampled,mean] [--json FILE]

For each checkpoint (a run's, with a herd of two or more), the agent plays `--episodes`
whole episodes against every member of its herd (Monte Carlo: the same initial states for
every member, `Evaluator.episodes`), once with agent and members sampling from their
Gaussians, as they act in training, and once with their mean actions, as the evaluation's
tests play. A one-way ANOVA over the
members (worker/rl/stats.py, one_way_anova) asks whether the agent's mean return differs
between members at all, and estimates the spread of the members' true mean returns
(between_sd: the spread the episodes' noise does not explain).

Training ranks the herd by R-hat, whose noise the run logged: the jackknife standard error
of each member's agent-phase estimate (metrics.jsonl, adversary_return_errors), averaged
over the `--window` iterations up to the checkpoint's. `signal_over_noise` is between_sd
over that error. Well below 1, the members' true differences are smaller than one
estimate's noise, so training's worst-k is drawn mostly by noise: for the agent, close to
RAP's uniform draw.

Beside it, where the run went on past the checkpoint, how training ranked this very herd
for this very agent against the Monte Carlo ranking: the next iteration's adversary-phase
R-hat (taken before any update of that iteration; 4,000 steps a member), its Spearman
correlation with the members' mean returns, and the share of its k lowest (the worst-k
ROLAH updates) among the Monte Carlo's k lowest; a uniform draw of k of m scores k/m on
average. The checkpoint's own iteration would not do: its agent then trained against its
worst-k, which moves exactly those members up. The run's metrics are read from the run
directory the checkpoint lies in (RUN/checkpoints/iter-N.pt); without them, or without a
next iteration, those columns are empty.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.checkpoint import load_agent, load_herd
from worker.rl.eval_spec import EvalSpec
from worker.rl.evaluator import Evaluator
from worker.rl.report import read_metrics
from worker.rl.stats import fmt_p, one_way_anova

ACTIONS = {"sampled": False, "mean": True}
"""How agent and members act: both sample from their Gaussians (as in training, where
R-hat ranks the herd), or both take their mean actions (as the evaluation's tests do)."""


def member_returns(
    path: str, episodes: int, seed: int = 0, actions: tuple[str, ...] = tuple(ACTIONS)
) -> tuple[dict[str, Any], Any]:
    """The agent's whole-episode returns against each member, per way of acting (ACTIONS):
    {kind: (members, episodes) array}; and the agent (its config and iteration)."""
    agent, herd = load_agent(path), load_herd(path)
    if len(herd) < 2:
        raise SystemExit(f"{path}: a herd of {len(herd)}; the ANOVA needs two members or more")
    spec = EvalSpec.from_dict(
        {"episodes": episodes, "grid": "none", "noise": 0.0, "random_adversary": False,
         "seed": seed}
    )  # fmt: skip
    ev = Evaluator(agent, spec)
    try:
        weights = ev.pack(herd)
        adversary = np.arange(len(herd)).repeat(episodes)
        tables = {
            kind: ev.per_group(
                ev.episodes(
                    adversary, weights=weights, adversary_deterministic=d, agent_deterministic=d
                )
            )
            for kind, d in ACTIONS.items()
            if kind in actions
        }
    finally:
        ev.close()
    return tables, agent


def training_noise(run_dir: Path, iteration: int, window: int) -> dict[str, Any]:
    """The mean jackknife standard error of the members' agent-phase R-hat, and the mean
    spread (std across the herd) of R-hat, over the `window` iterations up to `iteration`;
    and the next iteration's adversary-phase R-hat (None where the run did not go on): taken
    before that iteration's updates, it ranks the checkpoint's own herd for the checkpoint's
    own agent."""
    every = read_metrics(run_dir) if (run_dir / "metrics.jsonl").is_file() else []
    records = [r for r in every if iteration - window < int(r["iteration"]) <= iteration]
    errors = [
        float(np.mean(r["adversary_return_errors"]))
        for r in records
        if r.get("adversary_return_errors") and None not in r["adversary_return_errors"]
    ]
    spreads = [float(np.std(r["adversary_returns"])) for r in records if r.get("adversary_returns")]
    after = next((r for r in every if int(r["iteration"]) == iteration + 1), {})
    return {
        "iterations": float(len(records)),
        "rhat_error": float(np.mean(errors)) if errors else None,
        "rhat_spread": float(np.mean(spreads)) if spreads else None,
        "next_rhat": after.get("adversary_returns_before") or None,
    }


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def ranking_agreement(rhat: list[float] | None, k: int, means: np.ndarray) -> dict[str, Any]:
    """How training's ranking matches the Monte Carlo one: Spearman's correlation of R-hat
    with the members' mean returns, and the share of R-hat's k lowest (the worst-k ROLAH
    picks) among the Monte Carlo's k lowest. None without an R-hat of the herd."""
    if not rhat or len(rhat) != len(means):
        return {"rank_correlation": None, "worst_k_overlap": None}
    rho = float(np.corrcoef(_ranks(np.asarray(rhat)), _ranks(means))[0, 1])
    picked = set(np.argsort(rhat, kind="stable")[:k].tolist())
    lowest = set(np.argsort(means, kind="stable")[:k].tolist())
    return {"rank_correlation": rho, "worst_k_overlap": len(picked & lowest) / k}


def spread_of(
    path: str, episodes: int, window: int, actions: tuple[str, ...] = tuple(ACTIONS)
) -> dict[str, Any]:
    """The ANOVA per way of acting, and training's R-hat noise beside it."""
    tables, agent = member_returns(path, episodes, actions=actions)
    run_dir = Path(path).resolve().parent.parent
    noise = training_noise(run_dir, agent.iteration, window)
    out: dict[str, Any] = {
        "checkpoint": path,
        "method": agent.config.method,
        "seed": agent.config.seed,
        "iteration": agent.iteration,
        "episodes": episodes,
        "training": noise,
    }
    for kind, table in tables.items():
        a = one_way_anova(table)
        error = noise["rhat_error"]
        out[kind] = {
            **a.to_dict(),
            "member_means": table.mean(axis=1).tolist(),
            "within_sd": math.sqrt(a.ms_within),
            "signal_over_noise": a.between_sd / error if error else None,
            **ranking_agreement(noise["next_rhat"], agent.config.k, table.mean(axis=1)),
        }
    return out


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def table_rows(results: list[dict[str, Any]]) -> list[str]:
    head = (
        "| run | iteration | actions | member means (min-max) | within-member sd | F | p | "
        "between-member sd | training's R-hat error | between sd / error | rank correlation | "
        "worst-k overlap |"
    )
    rows = [head, "|---" * 12 + "|"]
    for r in results:
        name = f"{r['method']} seed {r['seed']}"
        for kind in (k for k in ACTIONS if k in r):
            a = r[kind]
            rows.append(
                f"| {name} | {r['iteration']} | {kind} | {min(a['member_means']):.0f}-"
                f"{max(a['member_means']):.0f} | {a['within_sd']:.0f} | {a['f']:.2f} | "
                f"{fmt_p(a['p'])} | {a['between_sd']:.1f} | "
                f"{_fmt(r['training']['rhat_error'])} | {_fmt(a['signal_over_noise'], '.2f')} | "
                f"{_fmt(a['rank_correlation'], '.2f')} | {_fmt(a['worst_k_overlap'], '.2f')} |"
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT")
    p.add_argument("--episodes", type=int, default=20, help="episodes per member [20]")
    p.add_argument("--window", type=int, default=10, help="training iterations averaged [10]")
    p.add_argument("--actions", default="sampled,mean", help="sampled, mean or both [sampled,mean]")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = p.parse_args(argv)
    actions = tuple(a.strip() for a in args.actions.split(","))
    if not actions or any(a not in ACTIONS for a in actions):
        p.error(f"--actions: a comma-separated subset of {', '.join(ACTIONS)}")
    if args.episodes < 2:
        p.error("--episodes: at least 2 (the ANOVA needs a spread within each member)")
    if args.window < 1:
        p.error("--window: at least 1")
    results = [spread_of(c, args.episodes, args.window, actions) for c in args.checkpoints]
    print("\n".join(table_rows(results)))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
