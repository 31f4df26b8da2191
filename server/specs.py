"""Turn validated requests into the job specs workers run.

A train spec is the full TrainConfig as a dict (so a job is reproducible
whatever the defaults become); TrainConfig.validate() adds the cross-field
checks (worst_k <= herd_size, the env's bodies), reported as 422s naming the
field. An evaluate spec names a checkpoint row, or an outside policy
(server/policy_store.py), by id, never a path. Neither check loads MuJoCo
(tests/unit/test_options.py holds the API process to it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import HTTPException

from server import policy_store
from server.db import Database
from server.models import Checkpoint
from server.schemas import EvaluateJobCreate, TrainSpec
from worker.rl.config import ConfigError, TrainConfig
from worker.rl.eval_spec import EvalSpec, SpecError


def _invalid(loc: list[str | int], message: str) -> HTTPException:
    return HTTPException(422, detail=[{"loc": loc, "msg": message, "type": "value_error"}])


def train_config(spec: TrainSpec) -> TrainConfig:
    """The TrainConfig of a request, validated; raises a 422 naming the field."""
    try:
        return TrainConfig.from_dict({**spec.model_dump(), "num_procs": 1}).validate()
    except ConfigError as e:
        raise _invalid(["body", "config", e.field], e.message) from e


def train_spec(spec: TrainSpec) -> dict[str, Any]:
    config = train_config(spec).to_dict()
    config.pop("num_procs", None)  # an option with api=False: the worker chooses
    return config


def _checkpoint(db: Database, checkpoint_id: int, field: str) -> Checkpoint:
    with db.read() as s:
        row = s.get(Checkpoint, checkpoint_id)
    if row is None:
        raise _invalid(["body", field], f"no checkpoint with id {checkpoint_id}")
    return row


def _policy(root: Path | None, policy_id: str) -> dict[str, Any]:
    meta = None if root is None else policy_store.read_meta(root, policy_id)
    if meta is None:
        raise _invalid(["body", "policy_id"], f"no policy with id {policy_id}")
    return meta


def evaluate_spec(
    db: Database, payload: EvaluateJobCreate, root: Path | None = None
) -> dict[str, Any]:
    """The stored spec of an evaluation; EvalSpec.from_dict checks the tests (grid syntax).
    The agent is a checkpoint row or an outside policy stored under `root` (policy_id)."""
    tests = payload.tests.model_dump()
    try:
        EvalSpec.from_dict(tests)
    except SpecError as e:
        raise _invalid(["body", "tests", e.key], e.message) from e
    spec: dict[str, Any]
    if payload.policy_id is not None:
        meta = _policy(root, payload.policy_id)
        if tests["own_herd"]:
            raise _invalid(
                ["body", "tests", "own_herd"],
                "an outside policy has no herd of its own: set own_herd false "
                "(cross_herd_checkpoint_id names a ROLAH run's herd)",
            )
        spec = {"policy_id": meta["id"], "policy_format": meta["format"], "env_id": meta["env_id"]}
    else:
        assert payload.checkpoint_id is not None  # EvaluateJobCreate: exactly one
        row = _checkpoint(db, payload.checkpoint_id, "checkpoint_id")
        spec = {
            "checkpoint_id": row.id,
            "source_job_id": row.job_id,
            "source_iteration": row.iteration,
        }
    spec["tests"] = tests
    if payload.cross_herd_checkpoint_id is not None:
        other = _checkpoint(db, payload.cross_herd_checkpoint_id, "cross_herd_checkpoint_id")
        spec["cross_herd_checkpoint_id"] = other.id
    return spec
