"""The worst-k adversaries' updates on parallel threads against one after another, in one run.

A ROLAH trainer at the paper's settings (m = 10, k = 3, 3 x 256, batches of 4,000, TRPO,
Hopper-v5, 2 rollout processes) runs `--pairs` pairs of iterations after a first untimed
one, alternating how its updates run: "serial" one after another on the update cores'
torch threads (how the trainer ran them before worker/rl/parallel_updates.py), "parallel"
on parallel threads of one torch thread each (how it runs them now). Prints each
iteration's update and collection time and the medians' ratio. Not a test.

    .venv/bin/python benchmarks/bench_parallel_updates.py --pairs 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import worker.rl.trainer as trainer_module
from worker.rl.batches import torch_threads
from worker.rl.config import TrainConfig
from worker.rl.parallel_updates import run_updates
from worker.rl.trainer import HerdTrainer


def serial(updates: list[Callable[[], Any]], threads: int) -> list[Any]:
    with torch_threads(max(1, threads)):
        return [update() for update in updates]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--pairs", type=int, default=3)
    args = p.parse_args(argv)
    config = TrainConfig.from_dict(
        {"env_id": "Hopper-v5", "method": "rolah", "iterations": 100, "num_procs": 2}
    )
    times: dict[str, list[float]] = {"serial": [], "parallel": []}
    print(f"load before: {os.getloadavg()[0]:.2f}")
    with HerdTrainer(config) as trainer:
        trainer.run_iteration()
        for i in range(2 * args.pairs):
            mode = "serial" if i % 2 == 0 else "parallel"
            trainer_module.run_updates = serial if mode == "serial" else run_updates  # type: ignore[assignment]
            m = trainer.run_iteration().to_dict()
            times[mode].append(float(m["update_s"]))
            print(f"{mode:<8} update {m['update_s']:6.2f} s  collect {m['collect_s']:6.2f} s")
    s, q = statistics.median(times["serial"]), statistics.median(times["parallel"])
    print(f"median update: serial {s:.2f} s, parallel {q:.2f} s, ratio {s / q:.2f}")
    print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
