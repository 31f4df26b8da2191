"""What an evaluation runs: the spec's keys, the grid syntax and the normalization references.

`EvalSpec.from_dict` validates a spec (the job worker's JSON, or the CLI's
flags) and raises `SpecError(key, message)` naming the key, so the CLI can
name the flag and the service the JSON field. Parsing needs no MuJoCo.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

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


@dataclass
class EvalSpec:
    """Every option of an evaluation (the keys of `evaluate_checkpoint`'s spec)."""

    episodes: int = 5
    """Episodes per grid cell and per disturbance (each a fresh env, mean action)."""
    grid: Grid | None = field(default_factory=lambda: parse_grid(DEFAULT_GRID))
    noise: float = 0.1
    """Std of the Gaussian action noise; 0 skips that disturbance."""
    random_adversary: bool = True
    worst_adversary_seeds: int = 0
    """Fresh adversaries trained against the frozen agent; 0 skips."""
    worst_adversary_iterations: int = 50
    worst_adversary_batch_size: int = 0
    """Env steps per adversary per iteration; 0: the run's adversary_batch_size."""
    cross_herd: str | None = None
    """Checkpoint of another run whose herd the agent faces."""
    normalization: str = "reference"
    force_bound: float = 0.0
    """Adversary force bound per axis; 0: the run's max_force * adv_fraction."""
    adversary_deterministic: bool = True
    """Trained adversaries (worst, cross-herd) act with their mean action, as the agent
    does; False: they sample from their Gaussian, as in training."""
    horizon: int = 0
    """Episode length limit; 0: the run's horizon."""
    seed: int = 0
    num_procs: int = 1

    @classmethod
    def from_dict(cls, spec: dict[str, Any] | None) -> EvalSpec:
        spec = dict(spec or {})
        known = {f.name for f in dataclasses.fields(cls)}
        for key in spec:
            if key not in known:
                raise SpecError(key, f"unknown key; one of {sorted(known)}")
        grid = spec.pop("grid", DEFAULT_GRID)
        out = cls(**spec)
        if grid is None or isinstance(grid, Grid):
            out.grid = grid
        elif isinstance(grid, str):
            out.grid = parse_grid(grid)
        else:
            raise SpecError("grid", f"expected a string like {DEFAULT_GRID!r}, got {grid!r}")
        return out.validate()

    def validate(self) -> EvalSpec:
        _int_in("episodes", self.episodes, 1, MAX_EPISODES)
        _float_in("noise", self.noise, 0.0, 10.0)
        _bool("random_adversary", self.random_adversary)
        _bool("adversary_deterministic", self.adversary_deterministic)
        _int_in("worst_adversary_seeds", self.worst_adversary_seeds, 0, MAX_SEEDS)
        _int_in("worst_adversary_iterations", self.worst_adversary_iterations, 1, 100_000)
        _int_in("worst_adversary_batch_size", self.worst_adversary_batch_size, 0, 1_000_000)
        _float_in("force_bound", self.force_bound, 0.0, 1e4)
        _int_in("horizon", self.horizon, 0, 100_000)
        _int_in("seed", self.seed, 0, 2**32 - 1)
        _int_in("num_procs", self.num_procs, 0, 256)
        if self.normalization not in NORMALIZATIONS:
            raise SpecError("normalization", f"one of {list(NORMALIZATIONS)}")
        if self.cross_herd is not None and not isinstance(self.cross_herd, str):
            raise SpecError("cross_herd", "expected a checkpoint path")
        return self

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["grid"] = None if self.grid is None else self.grid.to_dict()
        return d


def reference_score(env_id: str) -> float:
    if env_id not in REFERENCE_SCORES:
        raise SpecError("normalization", f"no reference score for {env_id}; use 'nominal'")
    return REFERENCE_SCORES[env_id]


def _int_in(key: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SpecError(key, f"must be an integer, got {value!r}")
    if not low <= value <= high:
        raise SpecError(key, f"must be between {low} and {high}, got {value}")


def _float_in(key: str, value: object, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SpecError(key, f"must be a number, got {value!r}")
    if not low <= float(value) <= high:
        raise SpecError(key, f"must be between {low} and {high}, got {value}")


def _bool(key: str, value: object) -> None:
    if not isinstance(value, bool):
        raise SpecError(key, f"must be true or false, got {value!r}")
