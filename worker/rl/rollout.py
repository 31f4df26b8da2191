"""The batched rollout engine: many envs stepped together, each policy in one batched forward.

A collection steps E environments for T steps. Each env is paired with one
member of the herd (or none); per step, the agent runs once on all E
observations and the whole herd runs as one stacked `baddbmm` per layer,
each env reading its own adversary's output. Evaluating the herd's m returns
is therefore one rollout, not m.

`RolloutEngine(env_id, bodies, force_bound, num_procs)` is the interface and
its factory: with one process it is a `LocalEngine` (the `stepping.EnvSlice`
runs in the caller), with more a `ProcessEngine`, which splits the envs over
child processes. Each env draws its reset noise and action noise from its own
generator, seeded by (seed, env id): the same envs start alike however they
are split, and a fixed split is deterministic (different splits may round
batched products differently).

Training collections are persistent: an env's episode runs on into the next
collection that names its id (as in SB3 and CleanRL), so the agent trains on
whole episodes of up to H steps whatever the batch size. An episode ends when
it terminates or reaches H (truncated: bootstrapped); the last step of a
collection is cut and bootstrapped too. Evaluation collections start fresh
envs and run whole episodes.

The data types (`CollectRequest`, `HerdWeights`, `Rollout`, `NO_ADVERSARY`,
`RANDOM_ADVERSARY`) live in `trajectories` and are re-exported here.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from multiprocessing.connection import wait as mp_wait
from typing import Any

import numpy as np
import torch

from worker.rl.cores import usable_cores
from worker.rl.stepping import EnvSlice
from worker.rl.trajectories import (
    NO_ADVERSARY,
    RANDOM_ADVERSARY,
    CollectRequest,
    HerdWeights,
    Rollout,
    concat_rollouts,
)

__all__ = [
    "NO_ADVERSARY",
    "RANDOM_ADVERSARY",
    "CollectRequest",
    "HerdWeights",
    "LocalEngine",
    "ProcessEngine",
    "Rollout",
    "RolloutEngine",
    "concat_rollouts",
    "default_num_procs",
    "plan_slices",
]


def default_num_procs() -> int:
    return usable_cores()


class RolloutEngine:
    """Runs collections of one env kind; `RolloutEngine(...)` builds the implementation.

    `num_procs` 1 gives a `LocalEngine`, more a `ProcessEngine`, 0 as many
    processes as this process may use CPUs. Either is a context manager that
    closes its processes.
    """

    num_procs: int

    def __new__(
        cls,
        env_id: str,
        bodies: tuple[str, ...] = (),
        force_bound: float = 1.25,
        num_procs: int = 1,
    ) -> RolloutEngine:
        if cls is RolloutEngine:
            cls = LocalEngine if (num_procs or default_num_procs()) == 1 else ProcessEngine
        return super().__new__(cls)

    def collect(self, req: CollectRequest, weights: HerdWeights) -> Rollout:
        """Run one collection; the rollout's env axis follows the request's."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, str]:
        """The persistent envs' states (for checkpoints), keyed by env id."""
        raise NotImplementedError

    def load_state_dict(
        self, states: dict[str, str], layout: list[np.ndarray] | None = None
    ) -> None:
        """Restore envs; with processes, `layout` (env ids per process) says where each lives."""
        raise NotImplementedError

    def close(self, abort: bool = False) -> None:
        """Stop the engine's processes, if any; `abort`: at once, not asked to."""

    def __enter__(self) -> RolloutEngine:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(abort=exc_type is not None)


class LocalEngine(RolloutEngine):
    """Every env in the calling process, stepped by one `EnvSlice` on one torch thread."""

    def __init__(
        self,
        env_id: str,
        bodies: tuple[str, ...] = (),
        force_bound: float = 1.25,
        num_procs: int = 1,
    ) -> None:
        self.env_id, self.bodies, self.force_bound = env_id, bodies, force_bound
        self.num_procs = 1
        self.envs = EnvSlice(env_id, bodies, force_bound)

    def collect(self, req: CollectRequest, weights: HerdWeights) -> Rollout:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self.envs.run(req, weights)
        finally:
            torch.set_num_threads(threads)

    def state_dict(self) -> dict[str, str]:
        states = self.envs.state_dict()
        return {str(k): v for k, v in sorted(states.items())}

    def load_state_dict(
        self, states: dict[str, str], layout: list[np.ndarray] | None = None
    ) -> None:
        self.envs.load_state_dict({int(k): v for k, v in states.items()})


def _process_main(conn: Any, env_id: str, bodies: tuple[str, ...], force_bound: float) -> None:
    torch.set_num_threads(1)
    envs = EnvSlice(env_id, bodies, force_bound)
    while True:
        msg = conn.recv()
        if msg is None:
            return
        command, payload = msg
        try:
            if command == "collect":
                conn.send(("ok", envs.run(*payload)))
            elif command == "state":
                conn.send(("ok", envs.state_dict()))
            elif command == "load":
                envs.load_state_dict(payload)
                conn.send(("ok", None))
        except Exception as exc:  # reported to the caller, which raises it
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class ProcessEngine(RolloutEngine):
    """The envs split over `num_procs` spawned processes, one `EnvSlice` each.

    A persistent env id stays in the process that first stepped it (new ids
    are dealt by `plan_slices`), so its episode goes on there whatever
    subset of envs a later request names.
    """

    def __init__(
        self,
        env_id: str,
        bodies: tuple[str, ...] = (),
        force_bound: float = 1.25,
        num_procs: int = 0,
    ) -> None:
        self.env_id, self.bodies, self.force_bound = env_id, bodies, force_bound
        self.num_procs = num_procs or default_num_procs()
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        self._owner: dict[int, int] = {}
        self._in_flight = False
        ctx = mp.get_context("spawn")
        for _ in range(self.num_procs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=_process_main, args=(child, env_id, bodies, force_bound), daemon=True
            )
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)

    def _call(self, messages: list[tuple[int, tuple[str, Any]]]) -> list[Any]:
        """Send each process its message; their answers in order. A process that dies
        meanwhile (the OOM killer, a signal) fails the call at once: its sentinel is waited
        on with the answers, so the call never waits for the others' slices first."""
        self._in_flight = True  # stays set if an exception (a cancel) cuts the call short
        for proc, msg in messages:
            self._conns[proc].send(msg)
        pending = {proc for proc, _ in messages}
        results: dict[int, Any] = {}
        while pending:
            answers: dict[Any, int] = {self._conns[p]: p for p in pending}
            deaths: dict[Any, int] = {self._procs[p].sentinel: p for p in pending}
            for ready in mp_wait([*answers, *deaths]):
                if ready in deaths:
                    who = deaths[ready]
                    if who in pending and not self._conns[who].poll():
                        raise self._died(who)
                    continue
                who = answers[ready]
                if who not in pending:
                    continue
                try:
                    status, payload = self._conns[who].recv()
                except (EOFError, OSError) as e:
                    raise self._died(who) from e
                if status != "ok":
                    raise RuntimeError(f"rollout process {who} failed: {payload}")
                results[who] = payload
                pending.discard(who)
        self._in_flight = False
        return [results[proc] for proc, _ in messages]

    def _died(self, proc: int) -> RuntimeError:
        process = self._procs[proc]
        process.join(timeout=1)
        return RuntimeError(f"rollout process {proc} died (exit code {process.exitcode})")

    def _slices(self, req: CollectRequest) -> list[np.ndarray]:
        """Env indices per process; a persistent env goes to the process that holds it."""
        planned = plan_slices(req.adversary, self.num_procs)
        if not req.persistent:
            return planned
        ids = req.ids()
        owner = np.empty(len(ids), np.int64)
        for p, envs in enumerate(planned):
            for i in envs:
                owner[i] = self._owner.setdefault(int(ids[i]), p)
        key = np.where(req.adversary >= 0, req.adversary, np.iinfo(np.int64).max + req.adversary)
        return [
            np.array(sorted(np.flatnonzero(owner == p), key=lambda e: (key[e], e)), np.int64)
            for p in range(len(planned))
        ]

    def collect(self, req: CollectRequest, weights: HerdWeights) -> Rollout:
        used = [(p, envs) for p, envs in enumerate(self._slices(req)) if len(envs)]
        parts = self._call([(p, ("collect", (req.sliced(envs), weights))) for p, envs in used])
        order = np.argsort(np.concatenate([envs for _, envs in used]), kind="stable")
        return concat_rollouts(parts).select(order)

    def state_dict(self) -> dict[str, str]:
        states: dict[int, str] = {}
        for part in self._call([(p, ("state", None)) for p in range(self.num_procs)]):
            states.update(part)
        return {str(k): v for k, v in sorted(states.items())}

    def load_state_dict(
        self, states: dict[str, str], layout: list[np.ndarray] | None = None
    ) -> None:
        assert layout is not None, "processes need the env layout"
        parsed = {int(k): v for k, v in states.items()}
        messages: list[tuple[int, tuple[str, Any]]] = []
        for p, envs in enumerate(layout):
            part = {int(e): parsed[int(e)] for e in envs if int(e) in parsed}
            self._owner.update({e: p for e in part})
            messages.append((p, ("load", part)))
        self._call(messages)

    def close(self, abort: bool = False) -> None:
        """Stop the processes: asked to, or killed at once when a call was cut short
        (an interrupted collection runs on in them and would not read the request) or
        when `abort` (a job unwinding from a cancel or an error: a process still starting
        up would read the request only once its imports are done, seconds under load,
        and the worker's cancel grace counts those seconds)."""
        if self._in_flight or abort:
            for proc in self._procs:
                proc.kill()
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send(None)
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []


def plan_slices(adversary: np.ndarray, parts: int) -> list[np.ndarray]:
    """Env indices per process: as equal in size as possible, each adversary's envs
    dealt evenly over processes, herd members first and grouped, so that every
    slice can run the herd as one stacked forward."""
    n = len(adversary)
    parts = max(1, min(parts, n))
    key = np.where(adversary >= 0, adversary, np.iinfo(np.int64).max + adversary)
    order = np.lexsort((np.arange(n), key))
    slices: list[list[int]] = [[] for _ in range(parts)]
    for rank, env in enumerate(order):
        slices[rank % parts].append(int(env))
    return [np.array(sorted(s, key=lambda e: (key[e], e)), dtype=np.int64) for s in slices]
