"""Request and response models of the REST API (JobCreate / JobPublic shapes).

Every request model forbids unknown fields, takes strict types (no "1e3"
for an int, no `true` for a number) and finite numbers only, and bounds
every size (docs/promises.md, promise 14). TrainSpec and EvalTests are not
written here: they are derived from the options that TrainConfig and
EvalSpec declare (worker/rl/options.py), the same declaration as the CLI's
flags, so a field's bounds, default and description (in /openapi.json, which
the dashboard builds its form from) are those of the flag. Cross-field checks
are TrainConfig.validate()'s and EvalSpec.from_dict()'s (server/specs.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from worker.rl.config import TrainConfig
from worker.rl.eval_spec import EvalSpec
from worker.rl.options import Option, options

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
NO_NUL = r"^[^\x00]*$"
"""Text stored in a column: no NUL character (PostgreSQL's text types refuse it)."""

M = TypeVar("M", bound=BaseModel)


def api_field(o: Option) -> tuple[Any, Any]:
    """The (annotation, Field) of an option: its type, bounds, default and doc."""
    base, optional, is_list = o.user_shape
    tp = _scalar(o, base)
    if is_list:
        tp = list[tp]  # type: ignore[valid-type]
    if optional:
        tp = tp | None
    lengths = {"min_length": o.min_items, "max_length": o.max_items} if is_list else {}
    info = Field(default=o.user_default, description=o.doc, **_given(lengths))
    return tp, info


def _scalar(o: Option, base: Any) -> Any:
    """The type of one value (of each item for a list), with the option's bounds."""
    if o.choices is not None:
        return Literal[o.choices]  # type: ignore[valid-type]
    kw = _given({"ge": o.low, "le": o.high, "max_length": o.max_length, "pattern": o.pattern})
    return Annotated[base, Field(**kw)] if kw else base


def _given(kw: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}


def from_options(config_class: type) -> Callable[[type[M]], type[M]]:
    """Class decorator: the model with one field per `api` option of `config_class`.

    The decorated class gives the name (the OpenAPI component), the doc and the
    model_config; its fields are the options', in their declared order.
    """

    def build(model: type[M]) -> type[M]:
        fields = {o.name: api_field(o) for o in options(config_class) if o.api}
        return create_model(  # type: ignore[call-overload, no-any-return]
            model.__name__,
            __config__=model.model_config,
            __doc__=model.__doc__,
            __module__=model.__module__,
            **fields,
        )

    return build


class DerivedModel(BaseModel):
    """The base of a `from_options` model, for the type checker only (the fields are dynamic)."""

    if TYPE_CHECKING:

        def __getattr__(self, name: str) -> Any: ...


@from_options(TrainConfig)
class TrainSpec(DerivedModel):
    """A training run; omitted fields take the paper's values (TrainConfig's defaults).

    The fields are TrainConfig's options (worker/rl/config.py) but num_procs and extra.
    """

    model_config = STRICT


@from_options(EvalSpec)
class EvalTests(DerivedModel):
    """The robustness tests of an evaluation: the keys of the RL core's EvalSpec, bounded.

    Omitted keys take EvalSpec's defaults; `grid: null` skips the mass x friction grid.
    Another run's herd is named by checkpoint id (`cross_herd_checkpoint_id` on the job),
    never by a path.
    """

    model_config = STRICT


class TrainJobCreate(BaseModel):
    model_config = STRICT

    kind: Literal["train"]
    name: str | None = Field(default=None, max_length=200, pattern=NO_NUL)
    config: TrainSpec = TrainSpec()


class EvaluateJobCreate(BaseModel):
    model_config = STRICT

    kind: Literal["evaluate"]
    name: str | None = Field(default=None, max_length=200, pattern=NO_NUL)
    checkpoint_id: int | None = Field(default=None, ge=1, le=2**62)
    """Id of a checkpoint row (GET /jobs/{id}/checkpoints), the agent to evaluate."""
    policy_id: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")
    """Or id of an outside policy (POST /policies), the agent to evaluate; exactly one."""
    cross_herd_checkpoint_id: int | None = Field(default=None, ge=1, le=2**62)
    """Id of another run's checkpoint whose herd the agent faces (cross-validation)."""
    tests: EvalTests = EvalTests()

    @model_validator(mode="after")
    def _one_agent(self) -> EvaluateJobCreate:
        if (self.checkpoint_id is None) == (self.policy_id is None):
            raise ValueError("checkpoint_id, policy_id: give exactly one of the two")
        return self


JobCreate = Annotated[TrainJobCreate | EvaluateJobCreate, Field(discriminator="kind")]


class Progress(BaseModel):
    iteration: int
    total: int | None
    fraction: float | None


class JobPublic(BaseModel):
    id: int
    kind: str
    name: str | None
    status: str
    spec: dict[str, Any]
    attempt: int
    crash_count: int
    max_retries: int
    progress: Progress
    worker_id: str | None
    cancel_requested: bool
    error: str | None
    result: dict[str, Any] | None
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None
    lease_expires_at: float | None
    study_id: int | None = None
    """The study this job is a step of (GET /studies/{id}); None for a job submitted alone."""
    study_step: str | None = None
    """Its step's id in the study (`train/Hopper-v5/rolah/seed0`)."""


class JobsPublic(BaseModel):
    items: list[JobPublic]
    count: int
    limit: int
    offset: int


class EventPublic(BaseModel):
    at: float
    from_status: str | None
    to_status: str
    attempt: int
    message: str | None


class MetricPublic(BaseModel):
    iteration: int
    attempt: int
    created_at: float
    data: dict[str, Any]


class MetricsPublic(BaseModel):
    items: list[MetricPublic]
    next_after: int | None
    """Pass as `after` to get the next page; null when this page is the last so far."""


class FilePublic(BaseModel):
    id: int
    job_id: int
    size: int
    sha256: str
    created_at: float
    download_url: str


class CheckpointPublic(FilePublic):
    iteration: int
    attempt: int


class ArtifactPublic(FilePublic):
    name: str
    content_type: str


class WorkerPublic(BaseModel):
    id: str
    hostname: str
    pid: int
    state: str
    job_id: int | None
    started_at: float
    last_seen_at: float
    alive: bool


class Health(BaseModel):
    status: str
    database: str
    version: str
