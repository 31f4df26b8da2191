"""Does R-hat choose the worst-k that the paper's discounted return chooses?

    .venv/bin/python benchmarks/bench_ranking.py [--windows 12] [--truth-episodes 150]
        [--store /work/rolah-checkpoints/paper-table1] [--out docs/learning/ranking.json]
    .venv/bin/python benchmarks/bench_ranking.py --print docs/learning/ranking.json

The paper ranks adversaries by the agent's discounted return (gamma 0.995); the trainer's
R-hat estimates the undiscounted one. Real trained policies, restored from the paper
study's history (benchmarks/restore_checkpoints.py): a Hopper agent against a herd of 10
whose members make it fall at different rates. Per herd:

- the truth: whole episodes from fresh starts (`--truth-episodes` per member, the agent
  and the herd sampling their actions, as in training), their mean return undiscounted
  and discounted, and the worst k = 3 of each;
- at the trainer's budget (4 envs x 1,000 steps = 4,000 steps per member, the adversary
  phase at the paper's settings), `--windows` times: R-hat as the trainer computes it
  (persistent windows, the herd's hazard prior), the discounted R-hat
  (`estimate_return(..., discount=0.995)`, with the herd's age profile of the reward) on
  the same windows, and the mean return of the whole episodes completed in a window of the
  same budget from fresh starts (Monte Carlo at equal budget), both ways;
- the overlap of each estimate's worst-k with each truth's: its mean over the windows
  with a 95 % interval (t over windows; consecutive windows share their episodes' phases,
  so the interval is a little optimistic), against chance, k^2 / m.

Prints the tables, writes the JSON to --out. docs/rl-core.md has the figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.estimators import AgeRewardPrior, HazardPrior, estimate_return, step_ages
from worker.rl.stats import t_quantile
from worker.rl.trajectories import CollectRequest, HerdWeights, Rollout

ROOT = Path(__file__).resolve().parent.parent
STORE = Path("/work/rolah-checkpoints/paper-table1")
ENV, H, K, GAMMA, ENVS_PER_MEMBER, STEPS = "Hopper-v5", 1000, 3, 0.995, 4, 1000
CASES = (
    ("baseline agent vs ROLAH's herd (seed 0)", "none-seed0", "rolah-seed0"),
    ("baseline agent vs ROLAH-all's herd (seed 0)", "none-seed0", "rolah-all-seed0"),
)
ESTIMATORS = ("r_hat", "r_hat_discounted", "mc_budget", "mc_budget_discounted")


def open_case(store: Path, agent_run: str, herd_run: str) -> tuple[Any, HerdWeights, int]:
    """An engine and the packed weights of an agent against another run's herd."""
    from worker.rl.checkpoint import load_agent
    from worker.rl.rollout import RolloutEngine
    from worker.rl.worst_case import foreign_herd

    agent = load_agent(store / ENV / agent_run / "iter-000500.pt")
    herd, src = foreign_herd(str(store / ENV / herd_run / "iter-000500.pt"), agent)
    engine = RolloutEngine(ENV, src.bodies, src.max_force * src.adv_fraction, num_procs=1)
    return engine, HerdWeights.pack(agent.normalizer, agent.policy, herd), len(herd)


def episode_sums(rollout: Rollout, discount: float) -> list[list[float]]:
    """Per env, the (discounted) return of each episode the collection completed, for
    collections whose envs all start from a reset."""
    assert rollout.rewards is not None and rollout.terminated is not None
    assert rollout.truncated is not None
    ages = step_ages(rollout)
    disc = rollout.rewards * discount**ages
    ends = rollout.terminated | rollout.truncated
    out: list[list[float]] = []
    for e in range(disc.shape[1]):
        stops = np.flatnonzero(ends[:, e])
        starts = np.concatenate([[0], stops + 1])
        sums = np.add.reduceat(disc[:, e], starts[starts < len(disc)])
        out.append(sums[: len(stops)].tolist())  # each ends at its stop; a cut one is left
    return out


def truth(engine: Any, w: HerdWeights, m: int, episodes: int, seed: int) -> dict[str, Any]:
    """Each member's mean return of whole episodes, undiscounted and discounted, with SEs."""
    per = {1.0: [[] for _ in range(m)], GAMMA: [[] for _ in range(m)]}  # type: ignore[var-annotated]
    chunk = 50
    for c in range(-(-episodes // chunk)):
        n = min(chunk, episodes - c * chunk)
        adv = np.repeat(np.arange(m), n)
        req = CollectRequest(adversary=adv, seed=seed + c, n_episodes=1, horizon=H)
        rollout = engine.collect(req, w)
        for g, sums in per.items():
            for e, s in enumerate(episode_sums(rollout, g)):
                sums[int(adv[e])].append(s[0])
    out: dict[str, Any] = {}
    for name, g in (("undiscounted", 1.0), ("discounted", GAMMA)):
        x = [np.asarray(v) for v in per[g]]
        out[name] = {
            "mean": [float(v.mean()) for v in x],
            "se": [float(v.std(ddof=1) / np.sqrt(len(v))) for v in x],
            "worst_k": worst_k([float(v.mean()) for v in x]),
        }
    return out


def worst_k(values: list[float]) -> list[int]:
    return sorted(int(i) for i in np.argsort(values, kind="stable")[:K])


def windows(engine: Any, w: HerdWeights, m: int, n: int, seed: int) -> list[dict[str, list]]:
    """`n` windows at the trainer's budget: each estimator's value per member."""
    groups = [np.arange(g * ENVS_PER_MEMBER, (g + 1) * ENVS_PER_MEMBER) for g in range(m)]
    adv = np.repeat(np.arange(m), ENVS_PER_MEMBER)
    prior, profile = HazardPrior(H), AgeRewardPrior(H)
    fresh_ids = adv.size + np.arange(adv.size)
    out = []
    for i in range(n + 1):  # the first window is a burn-in: episodes at every phase
        req = CollectRequest(adversary=adv, seed=seed, n_steps=STEPS, horizon=H)
        rollout = engine.collect(req, w)
        ages = step_ages(rollout)
        assert rollout.terminated is not None and rollout.rewards is not None
        prior.observe(ages, rollout.terminated)
        profile.observe(ages, rollout.rewards)
        if i == 0:
            continue
        est: dict[str, list] = {
            "r_hat": [estimate_return(rollout, c, H, prior, ages[:, c]) for c in groups],
            "r_hat_discounted": [
                estimate_return(rollout, c, H, prior, ages[:, c], GAMMA, profile) for c in groups
            ],
        }
        fresh = CollectRequest(
            adversary=adv, seed=seed, n_steps=STEPS, horizon=H, fresh_start=True, env_ids=fresh_ids
        )
        done = engine.collect(fresh, w)
        for name, g in (("mc_budget", 1.0), ("mc_budget_discounted", GAMMA)):
            sums = episode_sums(done, g)
            est[name] = [float(np.mean([s for e in c for s in sums[int(e)]])) for c in groups]
        out.append(est)
    return out


def overlap_summary(per_window: list[dict[str, list]], truths: dict[str, Any]) -> dict:
    """Per estimator and truth: mean overlap of the worst-k over the windows, 95 % interval."""
    out: dict[str, Any] = {}
    for est in ESTIMATORS:
        out[est] = {}
        for name, t in truths.items():
            true = set(t["worst_k"])
            x = np.array([len(true & set(worst_k(wd[est]))) for wd in per_window], float)
            half = t_quantile(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
            out[est][name] = {
                "mean": float(x.mean()),
                "ci95": [float(x.mean() - half), float(x.mean() + half)],
                "all_k": float((x == K).mean()),
            }
    return out


def run_case(store: Path, case: tuple[str, str, str], n: int, episodes: int) -> dict:
    label, agent_run, herd_run = case
    t0 = time.perf_counter()
    engine, w, m = open_case(store, agent_run, herd_run)
    try:
        truths = truth(engine, w, m, episodes, seed=10_000)
        per_window = windows(engine, w, m, n, seed=1)
    finally:
        engine.close()
    same = truths["undiscounted"]["worst_k"] == truths["discounted"]["worst_k"]
    return {
        "case": label,
        "agent": f"{ENV}/{agent_run}",
        "herd": f"{ENV}/{herd_run}",
        "truth": truths,
        "truths_choose_the_same_worst_k": same,
        "overlap": overlap_summary(per_window, truths),
        "windows": per_window,
        "chance": K * K / m,
        "wall_time_s": time.perf_counter() - t0,
    }


def paired(r: dict[str, Any]) -> dict[str, Any]:
    """R-hat against the discounted R-hat on the same windows: how often they choose the
    same worst-k, and the mean difference of their overlaps with the discounted truth
    (discounted minus undiscounted) with a 95 % interval."""
    true = set(r["truth"]["discounted"]["worst_k"])
    a = [set(worst_k(w["r_hat"])) for w in r["windows"]]
    b = [set(worst_k(w["r_hat_discounted"])) for w in r["windows"]]
    d = np.array([len(true & y) - len(true & x) for x, y in zip(a, b, strict=True)], float)
    half = t_quantile(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return {
        "same_worst_k": float(np.mean([x == y for x, y in zip(a, b, strict=True)])),
        "overlap_gain": float(d.mean()),
        "ci95": [float(d.mean() - half), float(d.mean() + half)],
    }


def print_case(r: dict[str, Any]) -> None:
    t = r["truth"]
    print(f"\n{r['case']} ({r['agent']} vs {r['herd']}), {r['wall_time_s']:.0f} s")
    print("member  return (SE)        discounted (SE)")
    for i, (u, d) in enumerate(
        zip(t["undiscounted"]["mean"], t["discounted"]["mean"], strict=True)
    ):
        su, sd = t["undiscounted"]["se"][i], t["discounted"]["se"][i]
        print(f"{i:6d}  {u:7.0f} ({su:4.0f})     {d:6.1f} ({sd:4.1f})")
    print(
        f"true worst-{K}: undiscounted {t['undiscounted']['worst_k']}, discounted "
        f"{t['discounted']['worst_k']} (same: {r['truths_choose_the_same_worst_k']}); "
        f"chance overlap {r['chance']:.2f}"
    )
    print("estimator             vs undiscounted truth      vs discounted truth")
    for est in ESTIMATORS:
        cells = []
        for name in ("undiscounted", "discounted"):
            o = r["overlap"][est][name]
            cells.append(
                f"{o['mean']:.2f} [{o['ci95'][0]:.2f}, {o['ci95'][1]:.2f}] all {o['all_k']:.2f}"
            )
        print(f"{est:21s} " + "   ".join(cells))
    pr = paired(r)
    print(
        f"R-hat and its discounted variant choose the same worst-{K} in "
        f"{pr['same_worst_k']:.2f} of the windows; the discounted one's overlap with the "
        f"discounted truth minus R-hat's: {pr['overlap_gain']:+.2f} "
        f"[{pr['ci95'][0]:+.2f}, {pr['ci95'][1]:+.2f}]"
    )


def default_out() -> Path:
    for folder in ("learning", "benchmarks-data", "rl-core-data"):
        if (ROOT / "docs" / folder).is_dir():
            return ROOT / "docs" / folder / "ranking.json"
    return ROOT / "docs" / "rl-core-data" / "ranking.json"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--windows", type=int, default=12, help="windows at the trainer's budget")
    p.add_argument("--truth-episodes", type=int, default=150, help="whole episodes per member")
    p.add_argument("--store", type=Path, default=STORE, help="restored checkpoints")
    p.add_argument("--out", type=Path, default=default_out())
    p.add_argument("--print", type=Path, metavar="JSON", help="print a saved run, run nothing")
    args = p.parse_args(argv)
    if args.print is not None:
        for r in json.loads(args.print.read_text())["cases"]:
            print_case(r)
        return 0
    results = [run_case(args.store, c, args.windows, args.truth_episodes) for c in CASES]
    for r in results:
        print_case(r)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    settings = {"env": ENV, "k": K, "gamma": GAMMA, "budget_per_member": ENVS_PER_MEMBER * STEPS}
    settings.update(windows=args.windows, truth_episodes=args.truth_episodes)
    args.out.write_text(json.dumps({"settings": settings, "cases": results}, indent=1, default=str))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
