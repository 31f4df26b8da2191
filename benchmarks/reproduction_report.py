"""docs/reproduction-earlier.md from the stored results of the earlier, smaller protocol
(benchmarks/reproduce.py report --earlier); the paper-settings study's page,
docs/reproduction.md, is benchmarks/paper_page.py's.

Every number in the generated page comes from the JSON files in docs/reproduction/<env>/
(written by `reproduce.py run`) or, for the paper's column, from PAPER below (Table 1 and
the appendix's ablation table, typed from the paper). The hand-written reading is
docs/reproduction/reading.md, included as is.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from worker.rl.report import (
    GRID_ROWS,
    METHOD_LABELS,
    ROW_LABELS,
    mean_grids,
    normalization_heading,
    table_cell,
)
from worker.rl.stats import compare_methods, fmt_p

ENV_NAMES = {"Hopper-v5": "Hopper", "Walker2d-v5": "Walker2d", "HalfCheetah-v5": "Half-Cheetah"}
ROWS = ("none", "action_noise", "random_adversary", "worst_adversary")
TABLE1_METHODS = ("none", "rarl", "rap", "rolah")
PAPER: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    # env -> row -> method -> (mean, std): Table 1 and the ablation (ROLAH-all) of the paper.
    "Hopper-v5": {
        "none": {
            "none": (0.78, 0.003),
            "rarl": (0.79, 0.02),
            "rap": (0.84, 0.0),
            "rolah": (0.95, 0.01),
            "rolah-all": (0.86, 0.07),
        },
        "action_noise": {
            "none": (0.71, 0.001),
            "rarl": (0.74, 0.004),
            "rap": (0.80, 0.0),
            "rolah": (0.91, 0.006),
            "rolah-all": (0.81, 0.01),
        },
        "worst_adversary": {
            "none": (0.42, 0.03),
            "rarl": (0.54, 0.04),
            "rap": (0.70, 0.007),
            "rolah": (0.84, 0.14),
            "rolah-all": (0.63, 0.22),
        },
    },
    "HalfCheetah-v5": {
        "none": {
            "none": (0.77, 0.05),
            "rarl": (0.72, 0.03),
            "rap": (0.76, 0.02),
            "rolah": (0.87, 0.05),
        },
        "action_noise": {
            "none": (0.59, 0.2),
            "rarl": (0.76, 0.04),
            "rap": (0.67, 0.1),
            "rolah": (0.76, 0.16),
        },
        "worst_adversary": {
            "none": (0.16, 0.1),
            "rarl": (0.19, 0.05),
            "rap": (0.24, 0.36),
            "rolah": (0.52, 0.21),
        },
    },
    "Walker2d-v5": {
        "none": {
            "none": (0.85, 0.27),
            "rarl": (0.84, 0.43),
            "rap": (0.43, 0.02),
            "rolah": (0.84, 0.44),
        },
        "action_noise": {
            "none": (0.78, 0.31),
            "rarl": (0.80, 0.28),
            "rap": (0.36, 0.04),
            "rolah": (0.83, 0.37),
        },
        "worst_adversary": {
            "none": (0.36, 0.26),
            "rarl": (0.34, 0.12),
            "rap": (0.34, 0.22),
            "rolah": (0.68, 0.23),
        },
    },
}


def load_env(env_dir: Path) -> dict[str, Any]:
    """The stored results of one env: evaluations, cross-validations, training summaries."""
    evals, crosses, trains, weak = [], [], [], []
    for path in sorted(env_dir.glob("*.json")):
        name = path.name
        if name == "protocol.json":
            continue
        data = json.loads(path.read_text())
        if name.endswith(".eval.json"):
            evals.append(data)
        elif ".cross-" in name:
            crosses.append(data)
        elif name.endswith(".train.json"):
            trains.append(data)
        elif name.endswith(".weak.json"):
            weak.append(data)
    protocol = json.loads((env_dir / "protocol.json").read_text())
    return complete_seeds(
        {"evals": evals, "crosses": crosses, "trains": trains, "weak": weak, "protocol": protocol}
    )


def _seed(r: dict[str, Any]) -> int:
    return int(r["config"]["seed"] if "train_seed" not in r else r["train_seed"])


def complete_seeds(data: dict[str, Any]) -> dict[str, Any]:
    """Keep the seeds whose every method is evaluated, so each cell has the same seeds;
    the others are listed as in progress."""
    methods = {r["method"] for r in data["evals"]}
    seeds = sorted({_seed(r) for r in data["evals"]})
    done = [s for s in seeds if {r["method"] for r in data["evals"] if _seed(r) == s} == methods]
    partial = {
        s: sorted(r["method"] for r in data["evals"] if _seed(r) == s)
        for s in seeds
        if s not in done
    }
    out = {k: [r for r in v if _seed(r) in done] for k, v in data.items() if k != "protocol"}
    return {**out, "protocol": data["protocol"], "seeds": done, "partial": partial}


def cells(
    evals: list[dict[str, Any]], methods: tuple[str, ...], weak: list[dict[str, Any]] | None = None
) -> dict[str, dict[str, Any]]:
    """row -> method -> table cell (mean and 95 % interval over seeds of the normalized mean
    return, raw beside: worker.rl.report.seed_cell);
    `weak`: the worst-adversary runs at the weaker test bound (reproduce.py's WEAK)."""
    out: dict[str, dict[str, Any]] = {}
    for row in (*ROWS, *GRID_ROWS):  # table_cell keeps the runs that have the row
        out[row] = {m: table_cell([r for r in evals if r["method"] == m], row) for m in methods}
    if weak:
        out["weak"] = {}
        for m in methods:
            runs = [r for r in weak if r["method"] == m]
            out["weak"][m] = table_cell(runs, "worst_adversary") if runs else None
    return out


CELLS_NOTE = (
    "Cells (ours): the mean over training seeds of each run's normalized mean return, "
    "[its 95 % Student t interval over seeds, df = n - 1], (n = seeds), then the raw mean "
    "return (`raw`); one seed: no interval. The paper's cells: mean ± std as its tables "
    "print them."
)
EXTRA_LABELS = {**GRID_ROWS, "weak": "Worst adversary at 5 N"}


def fmt(cell: dict[str, Any] | None) -> str:
    """Mean [95 % interval over seeds] (n), raw mean beside; one seed has no spread over
    seeds, so no interval is printed."""
    if cell is None:
        return "-"
    raw = f", raw {cell['raw']['mean']:.0f}" if "raw" in cell else ""
    if cell["lower"] is None:
        return f"{cell['mean']:.2f} (n={cell['n']}){raw}"
    return f"{cell['mean']:.2f} [{cell['lower']:.2f}, {cell['upper']:.2f}] (n={cell['n']}){raw}"


def fmt_paper(env: str, row: str, method: str) -> str:
    value = PAPER.get(env, {}).get(row, {}).get(method)
    return "-" if value is None else f"{value[0]:.2f} ± {value[1]:.2f}"


def _label(row: str) -> str:
    return EXTRA_LABELS.get(row) or ROW_LABELS[row] + (
        " (std 0.1)" if row == "action_noise" else ""
    )


def table(
    env: str,
    evals: list[dict[str, Any]],
    methods: tuple[str, ...],
    weak: list[dict[str, Any]] | None = None,
) -> list[str]:
    """Our cell and the paper's side by side, the best of ours in bold."""
    c = cells(evals, methods, weak)
    head = "| disturbance | " + " | ".join(f"{METHOD_LABELS[m]}: ours | paper" for m in methods)
    lines = [head + " |", "|---|" + "---|---|" * len(methods)]
    for row in c:
        present = [c[row][m]["mean"] for m in methods if c[row][m] is not None]
        best = max(present) if present else None
        parts = []
        for m in methods:
            text = fmt(c[row][m])
            if c[row][m] is not None and c[row][m]["mean"] == best and len(present) > 1:
                text = f"**{text}**"
            parts.append(f"{text} | {fmt_paper(env, row, m)}")
        lines.append(f"| {ENV_NAMES.get(env, env)} ({_label(row)}) | " + " | ".join(parts) + " |")
    return lines


def cross_matrix(crosses: list[dict[str, Any]], methods: tuple[str, ...]) -> list[str]:
    """Rows: the agent's method; columns: whose herd it faces (its worst member)."""
    sources = [m for m in ("rarl", "rap", "rolah", "rolah-all") if m in methods]
    lines = [
        "| agent \\ herd of | " + " | ".join(METHOD_LABELS[s] for s in sources) + " | mean |",
        "|---|" + "---|" * (len(sources) + 1),
    ]
    for m in methods:
        row, values = [], []
        for s in sources:
            runs = [
                r
                for r in crosses
                if r["method"] == m and r["disturbances"]["cross_herd"]["source_method"] == s
            ]
            cell = table_cell(runs, f"cross_herd:{s}") if runs else None
            row.append("(own)" if s == m else fmt(cell))
            if cell is not None:
                values.append(cell["mean"])
        mean = f"{np.mean(values):.2f}" if values else "-"
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(row) + f" | {mean} |")
    return lines


def comparisons(
    evals: list[dict[str, Any]], methods: tuple[str, ...], weak: list[dict[str, Any]] | None = None
) -> list[str]:
    """Computed statements: ROLAH against each other method, per disturbance: Welch's test
    on the per-seed values, Holm-adjusted over every test of the env (worker.rl.stats)."""
    c = cells(evals, methods, weak)
    values = {
        row: {m: None if cell is None else cell["values"] for m, cell in by_method.items()}
        for row, by_method in c.items()
    }
    tests: dict[str, list[str]] = {}
    for comp in compare_methods(values, "rolah"):
        test = ""
        if comp.t is not None and comp.df is not None and comp.p is not None:
            test = f"t = {comp.t:.2f}, df = {comp.df:.1f}, p = {fmt_p(comp.p)}; "
        tests.setdefault(comp.row, []).append(
            f"{METHOD_LABELS[comp.method]} {comp.diff:+.2f} ({test}{comp.label})"
        )
    lines = []
    for row in c:
        ours = c[row].get("rolah")
        if ours is None:
            continue
        others = [m for m in methods if m != "rolah" and c[row][m] is not None]
        rank = 1 + sum(c[row][m]["mean"] > ours["mean"] for m in others)
        lines.append(
            f"- {_label(row)}: ROLAH ranks {rank} of {len(others) + 1}; "
            f"ROLAH minus " + "; ".join(tests.get(row, [])) + "."
        )
    return lines


COMPARISONS_NOTE = (
    "ROLAH minus each other method's mean normalized return, per disturbance: Welch's "
    "two-sided t test (unequal variances) over training seeds, p-values adjusted with "
    "Holm-Bonferroni over every test of this env (family-wise error 0.05); a pair with one "
    "seed on a side is not tested. Computed from the cells above:"
)


SMOOTH = 5
"""Iterations in the learning curves' moving average (one iteration's estimate is noisy)."""


def _moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` iterations, per run (row)."""
    out = np.empty_like(values)
    for j in range(values.shape[1]):
        out[:, j] = np.nanmean(values[:, max(0, j - window + 1) : j + 1], axis=1)
    return out


def curves_figure(trains: list[dict[str, Any]], path: Path, env: str) -> None:
    """Undisturbed return over agent env steps, mean and std band over seeds per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    for i, m in enumerate(METHOD_LABELS):
        runs = [t for t in trains if t["config"]["method"] == m]
        if not runs:
            continue
        n = min(len(t["curve"]) for t in runs)
        steps = np.array([p["agent_steps"] for p in runs[0]["curve"][:n]])
        values = np.array(
            [[p["undisturbed_return"] or np.nan for p in t["curve"][:n]] for t in runs]
        )
        values = _moving_average(values, SMOOTH)
        mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
        ax.plot(steps, mean, color=f"C{i}", label=f"{METHOD_LABELS[m]} (n={len(runs)})")
        ax.fill_between(steps, mean - std, mean + std, color=f"C{i}", alpha=0.15)
    ax.set_xlabel("agent env steps")
    ax.set_ylabel("return without disturbance (training rollouts)")
    ax.set_title(f"{env}: learning curves ({SMOOTH}-iteration mean), mean ± std over seeds")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def budget_lines(data: dict[str, Any]) -> list[str]:
    p, trains = data["protocol"], data["trains"]
    t, e = p["train"], p["evaluate"]
    lines = [
        "| | this study | the paper |",
        "|---|---|---|",
        f"| iterations T | {t['iterations']} | 500 |",
        f"| agent batch (env steps per iteration) | {t['batch_size']} | 4000 |",
        f"| adversary batch b_a (steps per adversary) | {t['adversary_batch_size']} | "
        "4000 (rllab's batch; the paper gives one batch size) |",
        f"| herd m, worst-k | {t['herd_size']}, {t['worst_k']} | 10, 3 |",
        f"| networks | {t['hidden_sizes']} | 256,256,256 |",
        f"| adversary force bound per axis | {t['max_force'] * t['adv_fraction']:g} N "
        "on the torso | RARL's (not stated in the paper) |",
        f"| seeds | {len({x['config']['seed'] for x in trains})} | 10 |",
        f"| worst adversary | {e['worst_adversary_seeds']} seeds x "
        f"{e['worst_adversary_iterations']} iterations x {e['worst_adversary_batch_size']} steps "
        "| 10 seeds |",
        f"| grid | {e['grid']}, {e['episodes']} episodes per cell | 11 x 11 (ranges not stated) |",
    ]
    wall: dict[str, list[float]] = {}
    for x in trains:
        wall.setdefault(x["config"]["method"], []).append(x["train_wall_time_s"])
    costs = [
        f"{METHOD_LABELS[m]} {np.mean(v) / 60:.1f} min"
        for m, v in sorted(wall.items(), key=lambda kv: list(METHOD_LABELS).index(kv[0]))
    ]
    steps = {x["config"]["method"]: x["env_steps"] for x in trains}
    lines += [
        "",
        "Training wall time per run (one core each, mean over seeds): " + ", ".join(costs) + ".",
        "Env steps per run (the herd's estimation rollouts included): "
        + ", ".join(f"{METHOD_LABELS[m]} {n / 1e6:.2f} M" for m, n in steps.items())
        + f"; every method trains its agent on the same {trains[0]['agent_steps'] / 1e3:.0f}k "
        "agent steps."
        if trains
        else "",
        f"Evaluation wall time: {sum(x['wall_time_s'] for x in data['evals']) / 60:.0f} min in all "
        f"({len(data['evals'])} checkpoints), cross-validation "
        f"{sum(x['wall_time_s'] for x in data['crosses']) / 60:.0f} min ({len(data['crosses'])}).",
    ]
    return lines


def env_section(env: str, data: dict[str, Any], doc_dir: Path, rel: str) -> list[str]:
    name = ENV_NAMES.get(env, env)
    slug = name.lower()
    evals, methods = (
        data["evals"],
        tuple(m for m in METHOD_LABELS if any(r["method"] == m for r in data["evals"])),
    )
    seeds = ", ".join(map(str, data["seeds"]))
    out = [
        f"## {name} ({env})",
        "",
        f"Seeds: {seeds} (complete)." if seeds else "No seed is complete yet.",
    ]
    for seed, done in data["partial"].items():
        out[-1] += f" Seed {seed} is in progress (evaluated so far: {', '.join(done)}; not shown)."
    if not data["seeds"]:
        return out + [""]
    out += ["", "### Budget", "", *budget_lines(data), ""]
    out += [f"### Table 1: return under disturbances, {normalization_heading(evals)}", ""]
    out += [CELLS_NOTE, ""]
    weak = data.get("weak")
    out += table(env, evals, tuple(m for m in TABLE1_METHODS if m in methods), weak) + [""]
    out += [COMPARISONS_NOTE, "", *comparisons(evals, methods, weak), ""]
    if "rolah-all" in methods:
        out += ["### The ablation: ROLAH (worst-k updated) against ROLAH-all", ""]
        pair = tuple(m for m in ("rolah-all", "rolah") if m in methods)
        out += table(env, evals, pair, weak) + [""]
    if data["crosses"]:
        out += ["### Cross-validation: each agent against the other methods' herds", ""]
        out += [
            "Normalized return against the worst member of the herd of the same seed's run "
            "of another method (mean [95 % interval over seeds] (n), raw beside).",
            "",
        ]
        out += cross_matrix(data["crosses"], methods) + [""]
    grids = mean_grids(evals)
    if grids:
        from worker.rl.eval_plots import figure_rows

        figure_rows(grids, str(doc_dir / f"{slug}-heatmaps.png"), "heatmap")
        figure_rows(grids, str(doc_dir / f"{slug}-histograms.png"), "histogram")
        out += ["### Figure 3: normalized return over mass (x) and friction (y)", ""]
        out += [f"![heatmaps]({rel}/{slug}-heatmaps.png)", ""]
        out += ["### Figure 4: distribution of the grid cells' normalized returns", ""]
        out += [f"![histograms]({rel}/{slug}-histograms.png)", ""]
    if data["trains"]:
        curves_figure(data["trains"], doc_dir / f"{slug}-curves.png", env)
        out += ["### Learning curves", "", f"![curves]({rel}/{slug}-curves.png)", ""]
    return out


def write_report(results_dir: Path, doc: Path) -> None:
    envs = [d for d in sorted(results_dir.iterdir()) if (d / "protocol.json").exists()]
    loaded = {d.name: load_env(d) for d in envs}
    rel = Path(os.path.relpath(results_dir.resolve(), doc.parent.resolve())).as_posix()
    parts = [
        "# Reproducing the paper's claims: the earlier, smaller protocol",
        "",
        "Generated by `python benchmarks/reproduce.py report --earlier` from the JSON results in "
        f"`{rel}/` (raw, committed); do not edit by hand. The paper's numbers are its Table 1 "
        "and its appendix's ablation table. Normalized return = mean return / D4RL's expert "
        "reference (Hopper 3234.3, Walker2d 4592.3, HalfCheetah 12135.0; docs/evaluation.md); "
        "each table's heading states the normalization its results carry. " + CELLS_NOTE,
        "",
        "These results come from an earlier, smaller protocol (a fifth of the paper's "
        "iterations, a quarter of its adversary batch, a 25 N torso force) and its own "
        "runner, which the study runner replaced (docs/studies.md); they were made with "
        "benchmarks/reproduce.py as it was until commit 2c472eb:",
        "",
        "```",
        *(
            f"python benchmarks/reproduce.py run --env {env} --seeds "
            + " ".join(map(str, [*d["seeds"], *d["partial"]]))
            for env, d in loaded.items()
            if d["seeds"] or d["partial"]
        ),
        "```",
        "",
        "The paper's protocol runs as a study: `python benchmarks/reproduce.py run` "
        "(studies/paper-table1.json); its page is [docs/reproduction.md](reproduction.md). "
        "This page's numbers are another protocol's: not comparable with that page's.",
        "",
    ]
    for env, data in loaded.items():
        parts += env_section(env, data, results_dir, rel)
    reading = results_dir / "reading.md"
    if reading.exists():
        parts += [reading.read_text().strip(), ""]
    doc.write_text("\n".join(parts))
