"""What an evaluation runs: the spec's keys, the grid syntax and the normalization references.

`EvalSpec` declares every option once (worker/rl/options.py); `rolah
evaluate`'s flags and the REST API's EvalTests derive from it.
`EvalSpec.from_dict` validates a spec (the job worker's JSON, or the CLI's
flags) and raises `SpecError(key, message)` naming the key, so the CLI can
name the flag and the service the JSON field. Parsing needs no MuJoCo.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from worker.rl.config import MAX_BATCH_SIZE, MAX_HORIZON, MAX_SEED
from worker.rl.options import check, option, stored_values

DEFAULT_GRID = "mass=0.5:1.5:11,friction=0.5:1.5:11"
NORMALIZATIONS = ("reference", "nominal")

REFERENCE_SCORES: dict[str, float] = {
    "Hopper-v5": 3234.3,
    "Walker2d-v5": 4592.3,
    "HalfCheetah-v5": 12135.0,
}
"""Expert returns per env: D4RL's REF_MAX_SCORE (d4rl/infos.py, Fu et al. 2020,
"D4RL: Datasets for Deep Data-Driven Reinforcement Learning"), measured there
on the gym -v2 tasks with a SAC expert. The v5 tasks keep the v2 rewards."""
REFERENCE_SOURCE = "D4RL REF_MAX_SCORE (d4rl/infos.py), expert SAC return on the gym -v2 task"

MAX_CELLS = 10_000
MAX_EPISODES = 1_000
MAX_SEEDS = 64
MAX_WORST_ITERATIONS = 10_000


class SpecError(ValueError):
    """An evaluation spec value is invalid; `key` names it."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


@dataclass(frozen=True)
class Grid:
    """Mass coefficients (x) times friction coefficients (y)."""

    mass: tuple[float, ...] = (1.0,)
    friction: tuple[float, ...] = (1.0,)
    mass_body: str | None = None
    """None: every body's mass is scaled; else only this body's."""

    @property
    def shape(self) -> tuple[int, int]:
        """(friction rows, mass columns): the layout of every grid array."""
        return len(self.friction), len(self.mass)

    @property
    def n_cells(self) -> int:
        return len(self.mass) * len(self.friction)

    def cells(self) -> list[tuple[float, float]]:
        """(mass, friction) per cell, row-major over (friction, mass)."""
        return [(m, f) for f in self.friction for m in self.mass]

    def to_dict(self) -> dict[str, Any]:
        return {
            "mass": list(self.mass),
            "friction": list(self.friction),
            "mass_body": self.mass_body,
        }


def _axis(key: str, text: str) -> tuple[float, ...]:
    """ "lo:hi:n" (n evenly spaced values, ends included) or one number."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            values = [float(parts[0])]
        elif len(parts) == 3:
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            if not 1 <= n <= 1000:
                raise SpecError("grid", f"{key}: steps must be between 1 and 1000, got {n}")
            if n == 1 and lo != hi:
                raise SpecError("grid", f"{key}: one step needs lo == hi, got {text!r}")
            values = np.round(np.linspace(lo, hi, n), 10).tolist()
        else:
            raise ValueError
    except ValueError as exc:
        if isinstance(exc, SpecError):
            raise
        msg = f"{key}: expected LO:HI:STEPS or one number, got {text!r}"
        raise SpecError("grid", msg) from None
    for v in values:
        if not (math.isfinite(v) and 0.0 < v <= 100.0):
            raise SpecError("grid", f"{key}: coefficients must be in (0, 100], got {v}")
    return tuple(float(v) for v in values)


def parse_grid(text: str) -> Grid | None:
    """ "mass=0.5:1.5:11,friction=0.5:1.5:11[,mass-body=torso]"; "" or "none": no grid."""
    if text.strip().lower() in ("", "none", "off"):
        return None
    found: dict[str, str] = {}
    for item in text.split(","):
        key, sep, value = item.strip().partition("=")
        if not sep or not value:
            raise SpecError("grid", f"expected KEY=VALUE, got {item.strip()!r}")
        if key not in ("mass", "friction", "mass-body"):
            raise SpecError("grid", f"unknown key {key!r}; use mass, friction, mass-body")
        if key in found:
            raise SpecError("grid", f"{key} given twice")
        found[key] = value
    grid = Grid(
        mass=_axis("mass", found["mass"]) if "mass" in found else (1.0,),
        friction=_axis("friction", found["friction"]) if "friction" in found else (1.0,),
        mass_body=found.get("mass-body"),
    )
    if grid.n_cells > MAX_CELLS:
        raise SpecError("grid", f"at most {MAX_CELLS} cells, got {grid.n_cells}")
    return grid


def _grid_option(value: object) -> Grid | None:
    """The grid option's parse: text (the CLI's, the API's) or an already parsed Grid."""
    if value is None or isinstance(value, Grid):
        return value
    if isinstance(value, str):
        return parse_grid(value)
    raise SpecError("grid", f"expected a string like {DEFAULT_GRID!r}, got {value!r}")


@dataclass
class EvalSpec:
    """Every option of an evaluation (the keys of `evaluate_checkpoint`'s spec).

    Each field is declared once with `option(...)` (worker/rl/options.py): `rolah
    evaluate`'s flags and the REST API's EvalTests are derived from it.
    """

    episodes: int = option(
        5,
        low=1,
        high=MAX_EPISODES,
        doc="Episodes per grid cell and per disturbance (each a fresh env, mean action).",
    )
    grid: Grid | None = option(
        parse_grid(DEFAULT_GRID),
        wire=str | None,
        wire_default=DEFAULT_GRID,
        parse=_grid_option,
        metavar="SPEC",
        max_length=200,
        pattern=r"^[A-Za-z0-9_.:,= -]*$",
        doc="Mass x friction grid: mass=LO:HI:N,friction=LO:HI:N[,mass-body=NAME] "
        "(one number for a fixed axis; a missing axis is 1.0); none skips the grid.",
    )
    noise: float = option(
        0.1, low=0.0, high=10.0, doc="Std of the Gaussian action noise; 0 skips that test."
    )
    random_adversary: bool = option(True, doc="Test against a uniformly random adversary.")
    worst_adversary_seeds: int = option(
        0,
        low=0,
        high=MAX_SEEDS,
        doc="Fresh adversaries trained against the frozen agent; 0 skips that test.",
    )
    worst_adversary_iterations: int = option(
        200,
        low=1,
        high=MAX_WORST_ITERATIONS,
        doc="The budget: most training iterations of each worst adversary (it stops "
        "earlier once its curve stops falling).",
    )
    worst_adversary_min_iterations: int = option(
        50,
        low=1,
        high=MAX_WORST_ITERATIONS,
        doc="No worst adversary stops training before this many iterations.",
    )
    worst_adversary_patience: int = option(
        20,
        low=0,
        high=MAX_WORST_ITERATIONS,
        doc="A worst adversary stops after this many iterations without a new low of its "
        "smoothed curve; 0: it trains the whole budget.",
    )
    worst_adversary_window: int = option(
        10,
        low=1,
        high=1000,
        doc="Width of the moving average that smooths a worst adversary's curve.",
    )
    worst_adversary_min_delta: float = option(
        0.01,
        low=0.0,
        high=1.0,
        doc="A new low must undercut the last by this fraction of the curve's start.",
    )
    worst_adversary_batch_size: int = option(
        4000,
        low=0,
        high=MAX_BATCH_SIZE,
        doc="Env steps per worst adversary per iteration; 0: the run's adversary_batch_size.",
    )
    own_herd: bool = option(
        True,
        doc="Self-cross-validation: test against every member of the checkpoint's own "
        "herd (runs with a herd); also the herd gap's side.",
    )
    cross_herd: str | None = option(
        None,
        metavar="CHECKPOINT",
        api=False,  # the API names another run's checkpoint by id (cross_herd_checkpoint_id)
        doc="Checkpoint of another run whose herd the agent faces.",
    )
    normalization: str = option(
        "reference",
        choices=NORMALIZATIONS,
        doc="reference: return / the env's expert score (D4RL); nominal: / the agent's "
        "undisturbed return.",
    )
    force_bound: float = option(
        0.0,
        low=0.0,
        high=1e4,
        doc="Adversary force bound per axis; 0: the run's max_force * adv_fraction.",
    )
    adversary_lower: bool = option(
        True,
        doc="Score each trained adversary (worst, own herd, cross herd) with its mean "
        "action and sampling, and take the lower; false: one way, as "
        "adversary_deterministic says.",
    )
    adversary_deterministic: bool = option(
        True,
        flag="--adversary-sample",
        doc="Where trained adversaries are scored one way (adversary_lower false): with "
        "their mean action; false: sampling from their Gaussian, as in training.",
    )
    horizon: int = option(
        0, low=0, high=MAX_HORIZON, doc="Episode length limit; 0: the run's horizon."
    )
    seed: int = option(
        0, low=0, high=MAX_SEED, doc="Seed of reset noise, action noise and adversaries."
    )
    num_procs: int = option(
        1,
        low=0,
        high=256,
        api=False,  # the service's worker chooses
        doc="Rollout processes; 0: one per core.",
    )

    @classmethod
    def from_dict(cls, spec: dict[str, Any] | None) -> EvalSpec:
        spec = dict(spec or {})
        known = {f.name for f in dataclasses.fields(cls)}
        for key in spec:
            if key not in known:
                raise SpecError(key, f"unknown key; one of {sorted(known)}")
        return cls(**stored_values(cls, spec)).validate()

    def validate(self) -> EvalSpec:
        """Every option's type and bounds (options.check); the grid's syntax is its parse."""
        check(self, SpecError)
        return self

    @property
    def adversary_action(self) -> str:
        """How trained adversaries are scored: "lower" (of both), "mean" or "sample"."""
        if self.adversary_lower:
            return "lower"
        return "mean" if self.adversary_deterministic else "sample"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["grid"] = None if self.grid is None else self.grid.to_dict()
        return d


def reference_score(env_id: str) -> float:
    if env_id not in REFERENCE_SCORES:
        raise SpecError("normalization", f"no reference score for {env_id}; use 'nominal'")
    return REFERENCE_SCORES[env_id]
