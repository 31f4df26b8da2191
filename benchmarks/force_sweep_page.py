"""The force sweep's section of docs/reproduction/worst-case.md and the page's figures.

`sweep_table(env, herd_sweep, sweep)`: the baseline's retention(F) per force: against its
ten strongest herd members at that force (`herd-sweep` files), against fresh attackers
(`sweep` files, at the forces a sitting ran), the random adversary, and the worst case of
those, with the force where the worst case's mean reaches the paper's share.
`figures(...)` draws retention(F) and the warm-started attackers' curves.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.paper_study import paper_retention
from worker.rl.stats import Interval, mean_interval
from worker.rl.worst_case import chosen_force

ENVS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")


def paper_share(env: str) -> float:
    """The paper's Table 1: the baseline's worst-adversary return over its undisturbed one."""
    share = paper_retention(env, "worst_adversary", "none")
    assert share is not None, env
    return share


Sweep = dict[str, dict[float, dict[str, Any]]]
"""run -> force -> an evaluation's results.json (fresh attackers and the random adversary)."""


def _seed(run: str) -> int:
    return int(run.removesuffix(".replacement").rsplit("-seed", 1)[1])


def sweep_curve(herd_sweep: dict[str, Any], sweep: Sweep) -> dict[float, dict[str, Any]]:
    """Per force, per baseline seed: retention against the herd members, the fresh
    attackers (None where not run at that force), the random adversary, and the worst."""
    out: dict[float, dict[str, Any]] = {}
    for run in sorted(herd_sweep, key=_seed):
        data = herd_sweep[run]
        u = float(data["none"]["mean"])
        for point in data["points"]:
            force = float(point["force_bound"])
            row = out.setdefault(force, {"runs": [], "herd": [], "fresh": [], "random": []})
            fresh = sweep.get(run, {}).get(force)
            fresh_r = (
                None
                if fresh is None
                else (fresh["disturbances"]["worst_adversary"]["worst_return"] / u)
            )
            row["runs"].append(run)
            row["herd"].append(point["worst_return"] / u)
            row["fresh"].append(fresh_r)
            row["random"].append(float(np.mean(point["random_returns"])) / u)
    for row in out.values():
        row["worst"] = [
            h if f is None else min(h, f) for h, f in zip(row["herd"], row["fresh"], strict=True)
        ]
        row["interval"] = mean_interval(row["worst"])
    return dict(sorted(out.items()))


def _ci(iv: Interval) -> str:
    if iv.lower is None or iv.upper is None:
        return f"{iv.mean:.3f}"
    return f"{iv.mean:.3f} [{iv.lower:.3f}, {iv.upper:.3f}]"


def _force_text(f: float | None, forces: list[float]) -> str:
    if f is None:
        return f"> {forces[-1]:g} N"
    if f == 0.0:
        return f"<= {forces[0]:g} N"
    return f"{f:.2f} N"


def _fresh(values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "not run"
    return f"{np.mean(got):.3f} (n={len(got)})"


def sweep_table(env: str, herd_sweep: dict[str, Any], sweep: Sweep) -> list[str]:
    curve = sweep_curve(herd_sweep, sweep)
    if not curve:
        return ["Pending: no herd sweep yet.", ""]
    head = [
        "force per axis",
        "n",
        "worst case: retention [95 % CI]",
        "herd members",
        "fresh attackers",
        "random adversary",
        "worst case per seed",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for force, row in curve.items():
        lines.append(
            f"| {force:g} N | {len(row['runs'])} | {_ci(row['interval'])} | "
            f"{np.mean(row['herd']):.3f} | {_fresh(row['fresh'])} | "
            f"{np.mean(row['random']):.3f} | " + ", ".join(f"{v:.3f}" for v in row["worst"]) + " |"
        )
    target = paper_share(env)
    forces = list(curve)
    pick = chosen_force(forces, [curve[f]["interval"] for f in forces], target)
    if pick["lower"] is None:
        band = "no interval: one seed"
    else:
        lo, hi = _force_text(pick["lower"], forces), _force_text(pick["upper"], forces)
        band = f"the 95 % band reaches it between {lo} and {hi}"
    return [
        *lines,
        "",
        f"The paper's baseline keeps {target:.2f} of its return against its worst adversary "
        f"(Table 1); ours keeps that share against its worst case at "
        f"**{_force_text(pick['force'], forces)}** per axis (the mean over seeds, "
        f"log-linear between the forces tried; {band}).",
        "",
    ]


def figures(
    herd_sweeps: dict[str, dict[str, Any]],
    sweeps: dict[str, Sweep],
    warm: dict[str, dict[str, dict[str, Any]]],
    out: Path,
) -> None:
    """force-sweep.png (retention(F) per env) and warm-attackers.png (their curves)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for ax, env in zip(axes, ENVS, strict=True):
        curve = sweep_curve(herd_sweeps.get(env, {}), sweeps.get(env, {}))
        if curve:
            f = list(curve)
            iv = [curve[x]["interval"] for x in f]
            ax.plot(f, [i.mean for i in iv], "o-", label="worst case")
            if all(i.lower is not None for i in iv):
                ax.fill_between(f, [i.lower for i in iv], [i.upper for i in iv], alpha=0.2)
            ax.plot(f, [np.mean(curve[x]["random"]) for x in f], "s--", label="random")
        ax.axhline(paper_share(env), color="k", lw=0.8, ls=":", label="paper's baseline share")
        ax.set_xscale("log")
        ticks = sorted(curve) or [1.25, 5.0, 20.0, 80.0]
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set_title(env)
        ax.set_xlabel("force bound per axis (N, log scale)")
        ax.set_ylim(-0.1, 1.15)
    axes[0].set_ylabel("retention (baseline)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "force-sweep.png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for ax, env in zip(axes, ENVS, strict=True):
        for run in sorted(warm.get(env, {})):
            w = warm[env][run]
            for curve in w["warm"]["smoothed_curves"]:
                ax.plot(np.asarray(curve) / w["none"]["mean"], lw=0.7)
        ax.set_title(env)
        ax.set_xlabel("attacker iteration")
    axes[0].set_ylabel("return / undisturbed (smoothed R-hat)")
    fig.tight_layout()
    fig.savefig(out / "warm-attackers.png", dpi=90, metadata={"Software": None})
    plt.close(fig)
