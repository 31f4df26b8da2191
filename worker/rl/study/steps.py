"""A study's steps as data: train, evaluate and cross, their dependencies, ids and digests.

For every env, method and seed:

- `train/ENV/METHOD/seedS`: the run (`config`: its TrainConfig, users' form);
- `evaluate/ENV/METHOD/seedS` after that train: the run's final checkpoint under the
  study's evaluation (`config`: its EvalSpec, own_herd set by cross_validation.self);
- `cross/ENV/METHOD/seedS/SOURCE` after both trains, for every SOURCE of
  cross_validation.methods other than METHOD: the run's final checkpoint against every
  member of SOURCE's run's herd (same env and seed); `config` is the EvalSpec without
  the cross_herd checkpoint, which the runner names (a path locally, a checkpoint id in
  the service);
- `gap/ENV/METHOD/seedS/iterI` after that train, for every iteration I of the spec's
  herd_gap_curve and every METHOD with a herd: the herd gap at the run's checkpoint of
  iteration I (`config`: the EvalSpec of the own herd and the worst adversary).

A step's `id` is stable (the same spec gives the same ids; adding seeds, envs or methods
adds steps and keeps the others'), so a store keyed by it (a directory, a database table)
tells finished steps from pending ones. Its `digest` hashes what the step computes (its
config and its dependencies' digests): a stored result of another digest is another
protocol's, which a store refuses instead of mixing in. Standard library only.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from worker.rl.study.spec import StudySpec

KINDS = ("train", "evaluate", "gap", "cross")


@dataclass(frozen=True)
class Step:
    id: str
    kind: str
    env_id: str
    method: str
    seed: int
    config: dict[str, Any]
    needs: tuple[str, ...] = ()
    """Ids of the steps that must finish first (train steps, whose checkpoints it reads)."""
    source: str | None = None
    """cross: the method whose run's herd the agent faces."""
    digest: str = ""
    iteration: int | None = None
    """gap: the iteration of the run's checkpoint it evaluates."""

    @property
    def run_name(self) -> str:
        return f"{self.method}-seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "env_id": self.env_id,
            "method": self.method,
            "seed": self.seed,
            "source": self.source,
            "needs": list(self.needs),
            "digest": self.digest,
            "config": self.config,
            **({} if self.iteration is None else {"iteration": self.iteration}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Step:
        return cls(
            id=d["id"],
            kind=d["kind"],
            env_id=d["env_id"],
            method=d["method"],
            seed=int(d["seed"]),
            config=dict(d["config"]),
            needs=tuple(d["needs"]),
            source=d.get("source"),
            digest=d["digest"],
            iteration=d.get("iteration"),
        )


def train_id(env_id: str, method: str, seed: int) -> str:
    return f"train/{env_id}/{method}/seed{seed}"


def evaluate_id(env_id: str, method: str, seed: int) -> str:
    return f"evaluate/{env_id}/{method}/seed{seed}"


def cross_id(env_id: str, method: str, seed: int, source: str) -> str:
    return f"cross/{env_id}/{method}/seed{seed}/{source}"


def gap_id(env_id: str, method: str, seed: int, iteration: int) -> str:
    return f"gap/{env_id}/{method}/seed{seed}/iter{iteration}"


def digest_of(
    kind: str, config: dict[str, Any], needs: list[str], iteration: int | None = None
) -> str:
    what: dict[str, Any] = {"kind": kind, "config": config, "needs": needs}
    if iteration is not None:  # a gap step's checkpoint (the other kinds' digests unchanged)
        what["iteration"] = iteration
    text = json.dumps(what, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def expand(spec: StudySpec) -> list[Step]:
    """Every step of the study, in a topological order: seed by seed (so a finished seed is
    complete), within a seed env by env, its trains (herd methods first, the costly ones),
    then the evaluations, then the herd-gap points, then the cross-validations."""
    steps: list[Step] = []
    digests: dict[str, str] = {}

    def add(kind: str, env: str, method: str, seed: int, config: dict[str, Any], **kw: Any) -> None:
        sid = kw.pop("id")
        needs = tuple(kw.pop("needs", ()))
        digest = digest_of(kind, config, [digests[n] for n in needs], kw.get("iteration"))
        digests[sid] = digest
        steps.append(Step(sid, kind, env, method, seed, config, needs, digest=digest, **kw))

    evaluate = spec.evaluate_values()
    cross = spec.cross_values()
    gap = spec.gap_values()
    order = sorted(spec.methods, key=lambda m: m == "none")
    for seed in spec.seeds:
        for env in spec.envs:
            for m in order:
                config = spec.train_values(env, m, seed)
                add("train", env, m, seed, config, id=train_id(env, m, seed))
            for m in order:
                needs = [train_id(env, m, seed)]
                add("evaluate", env, m, seed, evaluate, id=evaluate_id(env, m, seed), needs=needs)
            for m in (m for m in order if m != "none"):
                for at in sorted(spec.herd_gap_curve.iterations):
                    sid = gap_id(env, m, seed, at)
                    needs = [train_id(env, m, seed)]
                    add("gap", env, m, seed, gap, id=sid, needs=needs, iteration=at)
            for m in order:
                for source in spec.cross_validation.methods:
                    if source == m:
                        continue
                    needs = [train_id(env, m, seed), train_id(env, source, seed)]
                    sid = cross_id(env, m, seed, source)
                    add("cross", env, m, seed, cross, id=sid, needs=needs, source=source)
    return steps


def topological_order(steps: list[Step]) -> list[Step]:
    """The steps with every step after its dependencies, otherwise in the given order;
    ValueError for an unknown dependency, a duplicate id or a cycle."""
    by_id: dict[str, Step] = {}
    for s in steps:
        if s.id in by_id:
            raise ValueError(f"step {s.id} given twice")
        by_id[s.id] = s
    for s in steps:
        for n in s.needs:
            if n not in by_id:
                raise ValueError(f"step {s.id} needs {n}, which is not a step")
    done: set[str] = set()
    out: list[Step] = []
    pending = list(steps)
    while pending:
        left = []
        for s in pending:  # a step is emitted as soon as its dependencies are
            if all(n in done for n in s.needs):
                done.add(s.id)
                out.append(s)
            else:
                left.append(s)
        if len(left) == len(pending):
            raise ValueError(f"a cycle among {[s.id for s in pending]}")
        pending = left
    return out


def plan(spec: StudySpec) -> dict[str, Any]:
    """The expansion as JSON (what the store keeps beside the spec, and the service's
    jobs are made from): {"spec", "steps": [Step.to_dict()...]}."""
    return {"spec": spec.to_dict(), "steps": [s.to_dict() for s in topological_order(expand(spec))]}
