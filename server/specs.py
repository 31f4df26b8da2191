"""Turn validated requests into the job specs workers run.

A train spec is the full TrainConfig as a dict (so a job is reproducible
whatever the defaults become); TrainConfig.validate() adds the cross-field
checks (worst_k <= herd_size, the env's bodies), reported as 422s naming the
field. An evaluate spec names a checkpoint row by id, never a path. Neither
check loads MuJoCo (tests/unit/test_options.py holds the API process to it).
"""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException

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


def evaluate_spec(db: Database, payload: EvaluateJobCreate) -> dict[str, Any]:
    """The stored spec of an evaluation; EvalSpec.from_dict checks the tests (grid syntax)."""
    row = _checkpoint(db, payload.checkpoint_id, "checkpoint_id")
    tests = payload.tests.model_dump()
    try:
        EvalSpec.from_dict(tests)
    except SpecError as e:
        raise _invalid(["body", "tests", e.key], e.message) from e
    spec: dict[str, Any] = {
        "checkpoint_id": row.id,
        "source_job_id": row.job_id,
        "source_iteration": row.iteration,
        "tests": tests,
    }
    if payload.cross_herd_checkpoint_id is not None:
        other = _checkpoint(db, payload.cross_herd_checkpoint_id, "cross_herd_checkpoint_id")
        spec["cross_herd_checkpoint_id"] = other.id
    return spec
