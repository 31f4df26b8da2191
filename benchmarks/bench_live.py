"""Training iteration time with and without the live view, in one run.

One HerdTrainer runs alternating blocks of iterations: "off" blocks train
alone, "on" blocks also feed a LiveView (viser on 127.0.0.1, a websocket
client attached and reading, rollouts rendered off-screen at 240 x 240 every
`--render-every` iterations and streamed at `--fps`). Blocks alternate
(off, on, off, on, ...) so drift on a shared machine hits both alike. Prints
the median and mean iteration time of each and the ratio on / off (aim: < 1.10).

    .venv/bin/python benchmarks/bench_live.py [--blocks 6] [--per-block 5] [--herd 4]
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import worker.live  # noqa: F401  (MUJOCO_GL=egl before MuJoCo loads)
from worker.live.process import LiveProcess
from worker.live.view import LiveOptions
from worker.rl.config import TrainConfig
from worker.rl.trainer import HerdTrainer


def config(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        env_id="Hopper-v5",
        method="rolah",
        herd_size=args.herd,
        worst_k=1,
        iterations=100_000,
        batch_size=args.batch,
        adversary_batch_size=args.batch // 2,
        envs_per_adversary=4,
        horizon=1000,
        hidden_sizes=(64, 64),
        num_procs=1,
    ).validate()


def watch(port: int, stop: threading.Event, seen: dict[str, int]) -> threading.Thread:
    """A websocket client reading everything the live view sends, like a browser would."""
    import viser
    from websockets.sync.client import connect

    def run() -> None:
        protocol = f"viser-v{viser.__version__}"
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[protocol], max_size=None) as ws:  # type: ignore[list-item]
            while not stop.is_set():
                try:
                    message = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                seen["messages"] += 1
                seen["bytes"] += len(message)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def run_blocks(args: argparse.Namespace) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {"off": [], "on": []}
    options = LiveOptions(render_every=args.render_every, steps=args.steps, fps=args.fps)
    stop, seen = threading.Event(), {"messages": 0, "bytes": 0}
    with (
        HerdTrainer(config(args)) as trainer,
        LiveProcess("Hopper-v5", args.herd, "bench", options) as view,
    ):
        watch(view.wait_port(), stop, seen)
        trainer.run_iteration()  # warm-up
        for block in range(2 * args.blocks):
            mode = "on" if block % 2 else "off"
            if mode == "off":  # let a rollout of the last "on" block finish streaming
                time.sleep(args.steps / args.fps)
            for _ in range(args.per_block):
                start = time.perf_counter()
                metrics = trainer.run_iteration().to_dict()
                if mode == "on":
                    view.on_iteration(metrics, trainer)
                times[mode].append(time.perf_counter() - start)
            block_times = " ".join(f"{t:.2f}" for t in times[mode][-args.per_block :])
            print(f"block {block:2d} {mode:3s}: {block_times} s", flush=True)
        stop.set()
        mib = seen["bytes"] / 2**20
        n = seen["messages"]
        print(f"rollouts sent: {view.sent}; the client read {n} messages, {mib:.1f} MiB")
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--blocks", type=int, default=6, help="pairs of (off, on) blocks")
    p.add_argument("--per-block", type=int, default=5, help="iterations per block")
    p.add_argument("--herd", type=int, default=4)
    p.add_argument("--batch", type=int, default=2000)
    p.add_argument("--render-every", type=int, default=5)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--fps", type=float, default=20.0)
    args = p.parse_args()
    times = run_blocks(args)
    off, on = statistics.median(times["off"]), statistics.median(times["on"])
    for mode in ("off", "on"):
        t = times[mode]
        median, mean = statistics.median(t), statistics.mean(t)
        print(
            f"live view {mode:3s}: median {median:.3f} s, mean {mean:.3f} s ({len(t)} iterations)"
        )
    print(f"ratio on/off (median): {on / off:.3f}  ({100 * (on / off - 1):+.1f} %)")
    print(
        f"ratio on/off (mean):   {statistics.mean(times['on']) / statistics.mean(times['off']):.3f}"
    )


if __name__ == "__main__":
    main()
