"""A rollout process killed mid-collection (the OOM killer, a stray signal): the collection
fails at once with an error naming it, and the engine closes, never hangs."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from worker.rl.bench import _policies
from worker.rl.networks import RunningNormalizer
from worker.rl.rollout import CollectRequest, HerdWeights, ProcessEngine


def test_a_killed_rollout_process_fails_the_collection_and_never_hangs() -> None:
    agent, herd = _policies("Hopper-v5", 2)
    weights = HerdWeights.pack(RunningNormalizer(agent.obs_dim), agent, herd)
    engine = ProcessEngine("Hopper-v5", num_procs=2)
    errors: list[BaseException] = []
    long = CollectRequest(adversary=np.repeat(np.arange(2), 4), seed=0, n_steps=200_000)

    def collect() -> None:
        try:
            engine.collect(long, weights)
        except BaseException as e:
            errors.append(e)

    try:
        engine.collect(CollectRequest(adversary=np.arange(2), seed=0, n_steps=5), weights)
        worker = threading.Thread(target=collect, daemon=True)
        worker.start()
        time.sleep(1.0)  # well inside the long collection
        victim = engine._procs[1]  # the second: the call waits on the first's answer first
        os.kill(victim.pid, signal.SIGKILL)
        worker.join(timeout=60)
        assert not worker.is_alive(), "the collection hung on a dead process"
    finally:
        started = time.monotonic()
        engine.close()
        closed_in = time.monotonic() - started
    assert len(errors) == 1 and isinstance(errors[0], RuntimeError)
    assert "died" in str(errors[0]) and "-9" in str(errors[0])
    assert closed_in < 10 and not [p for p in engine._procs if p.is_alive()]


@pytest.mark.parametrize("proc", [0])
def test_a_process_killed_between_collections_fails_the_next_one(proc: int) -> None:
    agent, herd = _policies("Hopper-v5", 2)
    weights = HerdWeights.pack(RunningNormalizer(agent.obs_dim), agent, herd)
    req = CollectRequest(adversary=np.repeat(np.arange(2), 2), seed=0, n_steps=5)
    engine = ProcessEngine("Hopper-v5", num_procs=2)
    with engine:
        engine.collect(req, weights)
        os.kill(engine._procs[proc].pid, signal.SIGKILL)
        engine._procs[proc].join(timeout=10)
        with pytest.raises((RuntimeError, BrokenPipeError)):
            engine.collect(req, weights)
