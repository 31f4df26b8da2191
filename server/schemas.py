"""Request and response models of the REST API (JobCreate / JobPublic shapes).

Every request model forbids unknown fields, takes strict types (no "1e3"
for an int, no `true` for a number) and finite numbers only, and bounds
every size (PROMISES.md 14). Cross-field checks are TrainConfig.validate()'s.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from worker.rl.config import (
    MAX_BATCH_SIZE,
    MAX_HERD_SIZE,
    MAX_HIDDEN,
    MAX_ITERATIONS,
    MAX_SEED,
    METHODS,
    OPTIMIZERS,
)

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

EnvId = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9]{0,40}-v[0-9]{1,3}$")]
BodyName = Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")]
Hidden = Annotated[int, Field(ge=1, le=MAX_HIDDEN)]
Batch = Annotated[int, Field(ge=1, le=MAX_BATCH_SIZE)]

MethodName = Literal[METHODS]  # type: ignore[valid-type]
OptimizerName = Literal[OPTIMIZERS]  # type: ignore[valid-type]


class TrainSpec(BaseModel):
    """A training run; omitted fields take the paper's values (TrainConfig's defaults)."""

    model_config = STRICT

    env_id: EnvId = "Hopper-v5"
    method: MethodName = "rolah"
    optimizer: OptimizerName = "trpo"
    herd_size: int = Field(default=10, ge=0, le=MAX_HERD_SIZE)
    worst_k: int = Field(default=3, ge=1, le=MAX_HERD_SIZE)
    iterations: int = Field(default=500, ge=1, le=MAX_ITERATIONS)
    batch_size: Batch = 4000
    adversary_batch_size: Batch = 4000
    estimation_batch_size: int = Field(default=0, ge=0, le=MAX_BATCH_SIZE)
    envs_per_adversary: int = Field(default=4, ge=1, le=256)
    horizon: int = Field(default=1000, ge=1, le=100_000)
    hidden_sizes: list[Hidden] = Field(default=[256, 256, 256], min_length=1, max_length=8)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    checkpoint_interval: int = Field(default=10, ge=1, le=MAX_ITERATIONS)
    adversary_bodies: list[BodyName] = Field(default=[], max_length=16)
    max_force: float = Field(default=5.0, ge=0.0, le=1e4)
    adv_fraction: float = Field(default=0.25, ge=0.0, le=100.0)
    gamma: float = Field(default=0.995, ge=0.0, le=1.0)
    gae_lambda: float = Field(default=0.97, ge=0.0, le=1.0)
    max_kl: float = Field(default=0.01, ge=1e-6, le=1.0)


class EvalTests(BaseModel):
    """The robustness tests of an evaluation: the keys of the RL core's EvalSpec, bounded.

    Omitted keys take EvalSpec's defaults; `grid: null` skips the mass x friction grid.
    Another run's herd is named by checkpoint id (`cross_herd_checkpoint_id` on the job),
    never by a path.
    """

    model_config = STRICT

    episodes: int = Field(default=5, ge=1, le=1000)
    grid: str | None = Field(
        default="mass=0.5:1.5:11,friction=0.5:1.5:11",
        max_length=200,
        pattern=r"^[A-Za-z0-9_.:,= -]*$",
    )
    noise: float = Field(default=0.1, ge=0.0, le=10.0)
    random_adversary: bool = True
    worst_adversary_seeds: int = Field(default=0, ge=0, le=64)
    worst_adversary_iterations: int = Field(default=50, ge=1, le=10_000)
    worst_adversary_batch_size: int = Field(default=0, ge=0, le=MAX_BATCH_SIZE)
    normalization: Literal["reference", "nominal"] = "reference"
    force_bound: float = Field(default=0.0, ge=0.0, le=1e4)
    adversary_deterministic: bool = True
    horizon: int = Field(default=0, ge=0, le=100_000)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)


class TrainJobCreate(BaseModel):
    model_config = STRICT

    kind: Literal["train"]
    name: str | None = Field(default=None, max_length=200)
    config: TrainSpec = TrainSpec()


class EvaluateJobCreate(BaseModel):
    model_config = STRICT

    kind: Literal["evaluate"]
    name: str | None = Field(default=None, max_length=200)
    checkpoint_id: int = Field(ge=1, le=2**62)
    """Id of a checkpoint row (GET /jobs/{id}/checkpoints), the agent to evaluate."""
    cross_herd_checkpoint_id: int | None = Field(default=None, ge=1, le=2**62)
    """Id of another run's checkpoint whose herd the agent faces (cross-validation)."""
    tests: EvalTests = EvalTests()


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
