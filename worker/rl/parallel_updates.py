"""Independent policy updates on parallel threads: the worst-k adversaries' updates of one
iteration, RAP's members' and agent's updates from its shared batch.

Each update reads its own part of the batch and writes only its own networks, optimizer,
critic and generator, so they may run at once. With more than one core for updates and more
than one update, they run on Python threads (torch releases the GIL in its kernels), each
on one torch thread; else one after another with the cores' torch threads. Results are in
the updates' order either way, and the parallel path gives bit for bit what running them one
after another on one torch thread gives (tests/unit/test_parallel_updates.py).

Why: two torch threads per update on a busy 2-core machine spin against each other (the
updates of one iteration took 7.7-37 s instead of about 1 s under a load of 3; docs/
benchmarks.md), while one thread per update degrades gracefully and uses both cores.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from worker.rl.batches import torch_threads

T = TypeVar("T")


def run_updates(updates: list[Callable[[], T]], threads: int) -> list[T]:
    """Run `updates` (independent of each other) on up to `threads` cores; their results."""
    if threads <= 1 or len(updates) <= 1:
        with torch_threads(max(1, threads)):
            return [update() for update in updates]
    # torch's thread count is the process's: one for every update while they run
    with torch_threads(1), ThreadPoolExecutor(min(threads, len(updates))) as pool:
        return list(pool.map(lambda update: update(), updates))
