"""A ROLAH iteration through the service against the same iteration in process.

    .venv/bin/python benchmarks/bench_service.py [--iterations 3] [--json]

Three figures, measured in one run on this machine, at the paper's settings
(m = 10, k = 3, 3 x 256, batch 4,000, adversary batch 4,000, TRPO, Hopper-v5):

- `rolah_iteration_s`: `HerdTrainer` in this process with one rollout
  process per core, as `rolah train` runs it;
- `service_iteration_s`: the same config submitted to a real `rolah serve
  --workers 1` (its worker gets every core: cores / workers), the iteration's
  `wall_time_s` as its metrics record says;
- `service_one_core_iteration_s`: the same with `--worker-cores 1`, how every
  service job ran before a worker was given its share of the cores.

Each is the median over `--iterations` iterations after a first one that is
not timed (process start, first collection).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.helpers.service import start_service, stop_service, submit_train, wait_for
from worker.rl.config import TrainConfig
from worker.rl.trainer import HerdTrainer

PAPER = {"env_id": "Hopper-v5", "method": "rolah", "checkpoint_interval": 1000, "seed": 0}


def in_process(iterations: int) -> float:
    config = TrainConfig.from_dict({**PAPER, "iterations": iterations + 1, "num_procs": 0})
    with HerdTrainer(config) as trainer:
        times = [trainer.run_iteration().wall_time_s for _ in range(iterations + 1)]
    return statistics.median(times[1:])


def through_service(iterations: int, flags: list[str]) -> float:
    base = Path(tempfile.mkdtemp(prefix="rolah-bench-service-"))
    service = start_service(base / "data", base / "serve.log", workers=1, flags=flags)
    try:
        with service.client() as c:
            job = submit_train(c, {**PAPER, "iterations": iterations + 1})
            url = f"/api/v1/jobs/{job['id']}/metrics"

            def done() -> list[dict[str, Any]] | None:
                items = c.get(url, params={"limit": 1000}).json()["items"]
                return items if len(items) > iterations else None

            items = wait_for(done, 60 * (iterations + 2), "the job's metrics", every=1.0)
    finally:
        stop_service(service)
    return statistics.median(m["data"]["wall_time_s"] for m in items[1 : iterations + 1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--iterations", type=int, default=3, help="timed iterations per figure")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--service-only",
        action="store_true",
        help="only service_iteration_s (what `rolah bench` asks for, beside its own iteration)",
    )
    args = p.parse_args()
    if args.service_only:
        print(json.dumps({"service_iteration_s": through_service(args.iterations, [])}))
        return
    cli = in_process(args.iterations)
    service = through_service(args.iterations, [])
    one_core = through_service(args.iterations, ["--worker-cores", "1"])
    out = {
        "rolah_iteration_s": cli,
        "service_iteration_s": service,
        "service_one_core_iteration_s": one_core,
        "service_over_rolah": service / cli,
        "one_core_over_rolah": one_core / cli,
    }
    if args.json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        print(f"{k:30s} {v:.3f}")


if __name__ == "__main__":
    main()
