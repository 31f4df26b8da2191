"""The study spec: one JSON object, validated with errors naming the field by a dotted path.

    {
      "format": "rolah-study", "version": 1, "name": "smoke",
      "envs": ["Hopper-v5"], "methods": ["rarl", "rolah"], "seeds": [0, 1],
      "train": {TrainConfig fields},
      "method_overrides": {"rolah": {TrainConfig fields}},
      "evaluate": {EvalSpec fields},
      "cross_validation": {"methods": [...], "self": true, "evaluate": {EvalSpec fields}},
      "herd_gap_curve": {"iterations": [100, 200], "evaluate": {EvalSpec fields}},
      "report": {"interval": "student-t", "primary": {PrimaryEndpoints fields}}
    }

`train` and `method_overrides` take the fields of `TrainConfig` (worker/rl/config.py)
that the REST API takes, except the three the study sets itself (env_id, method, seed);
`evaluate` and `cross_validation.evaluate` the API's `EvalSpec` fields
(worker/rl/eval_spec.py) except own_herd, which `cross_validation.self` sets. Every
run's config is validated by `TrainConfig.validate`, every evaluation by
`EvalSpec.from_dict`; their errors come back as `StudyError(path, message)` with the
path of the value at fault (`train.batch_size`, `method_overrides.rap.herd_size`,
`envs[1]`, `cross_validation.evaluate.episodes`). `herd_gap_curve` measures the herd gap
at earlier checkpoints of every run with a herd: at each listed iteration (a multiple of
the runs' checkpoint_interval, before their last), the agent against its own herd and a
freshly trained worst adversary, nothing else (`herd_gap_curve.evaluate` over `evaluate`
and GAP_DEFAULTS). `report.primary` declares the study's primary endpoints (the tests its
verdict rests on, Holm-corrected over their family; every other test of the report is
exploratory): it shapes the report only, never a step's config or digest. Standard
library and the option declarations only: the API process can validate a study without
torch or MuJoCo.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from worker.rl.config import MAX_SEED, METHODS, ConfigError, TrainConfig
from worker.rl.env_catalog import ENV_SPECS
from worker.rl.eval_spec import EvalSpec, SpecError
from worker.rl.options import options

FORMAT = "rolah-study"
VERSION = 1
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
MAX_SEEDS = 100
MAX_DESCRIPTION = 2000
INTERVALS = ("student-t", "bootstrap")

SET_BY_STUDY = {"env_id": "envs", "method": "methods", "seed": "seeds"}
"""TrainConfig fields that each run takes from the study's lists."""
CROSS_DEFAULTS: dict[str, Any] = {
    "grid": "none",
    "noise": 0.0,
    "random_adversary": False,
    "worst_adversary_seeds": 0,
}
"""What a cross-validation evaluation skips unless `cross_validation.evaluate` asks for it:
it is the agent against another run's herd, nothing else (its undisturbed episodes are
always run: they normalize under `normalization` nominal)."""

GAP_DEFAULTS: dict[str, Any] = {"grid": "none", "noise": 0.0, "random_adversary": False}
"""What a herd-gap point skips unless `herd_gap_curve.evaluate` asks for it: it is the own
herd and the worst-adversary test (own_herd is always set)."""

TOP_KEYS = (
    "format",
    "version",
    "name",
    "description",
    "envs",
    "methods",
    "seeds",
    "train",
    "method_overrides",
    "evaluate",
    "cross_validation",
    "herd_gap_curve",
    "report",
)
CROSS_KEYS = ("methods", "self", "evaluate")
GAP_KEYS = ("iterations", "evaluate")
REPORT_KEYS = ("interval", "primary")
PRIMARY_KEYS = ("measure", "against", "reference", "methods", "envs", "correction", "alpha")
MEASURES = ("retention",)
"""retention: a run's mean return under the disturbance over its own undisturbed mean."""
AGAINST = ("worst_case", "worst_adversary", "own_herd", "random_adversary", "action_noise")
"""worst_case: the lowest return of every adversary tried against the agent (fresh, warm-
started and every herd member of the study); the others: that row of Table 1."""
CORRECTIONS = ("holm-study", "holm-env")
"""Holm over every primary endpoint of the study at once, or over each env's apart."""


class StudyError(ValueError):
    """A study spec value is invalid; `path` names it (`train.batch_size`, `methods[2]`)."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path}: {message}")
        self.path = path
        self.message = message


def api_fields(cls: type) -> dict[str, Any]:
    """The API's options of TrainConfig / EvalSpec with their defaults in the users' form."""
    return {o.name: o.user_default for o in options(cls) if o.api}


@dataclass(frozen=True)
class CrossValidation:
    methods: tuple[str, ...]
    """The herds every run faces: each listed method's run of the same env and seed (a run
    never faces its own method's here; `self` covers its own herd)."""
    self_: bool = True
    """Each run's evaluation also faces every member of its own herd (EvalSpec own_herd)."""
    evaluate: dict[str, Any] = field(default_factory=dict)
    """EvalSpec overrides of the cross evaluations (over `evaluate` and CROSS_DEFAULTS)."""


@dataclass(frozen=True)
class HerdGapCurve:
    iterations: tuple[int, ...] = ()
    """The earlier checkpoints (iterations) at which each herd run's gap is measured; the
    last iteration's is its evaluation's (none listed: no herd-gap steps)."""
    evaluate: dict[str, Any] = field(default_factory=dict)
    """EvalSpec overrides of the herd-gap evaluations (over `evaluate` and GAP_DEFAULTS)."""


@dataclass(frozen=True)
class PrimaryEndpoints:
    """The study's declared primary endpoints: per env, `reference` against each of
    `methods` on `measure` `against` a disturbance, Welch's test, Holm over the family
    `correction` names at `alpha`. Declared before the runs it judges; the report marks
    every other test exploratory."""

    measure: str
    against: str
    reference: str
    methods: tuple[str, ...]
    envs: tuple[str, ...]
    correction: str = "holm-study"
    alpha: float = 0.05

    def family(self) -> list[tuple[str, str]]:
        """Every (env, method) endpoint, env by env: the order the report lists them in."""
        return [(env, m) for env in self.envs for m in self.methods]

    def to_dict(self) -> dict[str, Any]:
        return {
            "measure": self.measure,
            "against": self.against,
            "reference": self.reference,
            "methods": list(self.methods),
            "envs": list(self.envs),
            "correction": self.correction,
            "alpha": self.alpha,
        }


@dataclass(frozen=True)
class StudySpec:
    name: str
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    train: dict[str, Any]
    method_overrides: dict[str, dict[str, Any]]
    evaluate: dict[str, Any]
    cross_validation: CrossValidation
    interval: str = "student-t"
    description: str = ""
    herd_gap_curve: HerdGapCurve = field(default_factory=HerdGapCurve)
    primary: PrimaryEndpoints | None = None
    """The declared primary endpoints (report.primary); None: every test is exploratory."""

    # -- what the steps run -------------------------------------------------------

    def train_values(self, env_id: str, method: str, seed: int) -> dict[str, Any]:
        """The run's TrainConfig in the users' form (every API field, defaults filled)."""
        values = {**api_fields(TrainConfig), **self.train}
        values.update(self.method_overrides.get(method, {}))
        values.update(env_id=env_id, method=method, seed=seed)
        return values

    def train_config(self, env_id: str, method: str, seed: int) -> TrainConfig:
        return TrainConfig.from_dict(self.train_values(env_id, method, seed)).validate()

    def evaluate_values(self) -> dict[str, Any]:
        """Every run's own evaluation (EvalSpec, users' form, every API field)."""
        return {**api_fields(EvalSpec), **self.evaluate, "own_herd": self.cross_validation.self_}

    def cross_values(self) -> dict[str, Any]:
        """A cross-validation evaluation: the runner adds the other run's checkpoint
        (cross_herd; the service: cross_herd_checkpoint_id)."""
        over = self.cross_validation.evaluate
        return {
            **api_fields(EvalSpec),
            **self.evaluate,
            **CROSS_DEFAULTS,
            **over,
            "own_herd": False,
        }

    def gap_values(self) -> dict[str, Any]:
        """A herd-gap point's evaluation (EvalSpec, users' form): the own herd and the
        worst adversary at an earlier checkpoint (the runner picks the checkpoint)."""
        over = self.herd_gap_curve.evaluate
        return {**api_fields(EvalSpec), **self.evaluate, **GAP_DEFAULTS, **over, "own_herd": True}

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON, every section present (what the study directory stores)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "name": self.name,
            "description": self.description,
            "envs": list(self.envs),
            "methods": list(self.methods),
            "seeds": list(self.seeds),
            "train": dict(self.train),
            "method_overrides": {m: dict(v) for m, v in self.method_overrides.items()},
            "evaluate": dict(self.evaluate),
            "cross_validation": {
                "methods": list(self.cross_validation.methods),
                "self": self.cross_validation.self_,
                "evaluate": dict(self.cross_validation.evaluate),
            },
            "herd_gap_curve": {
                "iterations": list(self.herd_gap_curve.iterations),
                "evaluate": dict(self.herd_gap_curve.evaluate),
            },
            "report": self._report_dict(),
        }

    def _report_dict(self) -> dict[str, Any]:
        report: dict[str, Any] = {"interval": self.interval}
        if self.primary is not None:
            report["primary"] = self.primary.to_dict()
        return report

    # -- parsing ---------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: Any) -> StudySpec:
        """Parse and validate; raises StudyError naming the first bad field."""
        if not isinstance(data, dict):
            raise StudyError("(spec)", f"must be a JSON object, got {type(data).__name__}")
        _known(data, TOP_KEYS, "")
        if data.get("format", FORMAT) != FORMAT:
            raise StudyError("format", f"must be {FORMAT!r}, got {data['format']!r}")
        if data.get("version", VERSION) != VERSION:
            raise StudyError("version", f"must be {VERSION}, got {data['version']!r}")
        name = data.get("name", "study")
        if not isinstance(name, str) or not re.fullmatch(NAME_PATTERN, name):
            raise StudyError("name", f"must match {NAME_PATTERN}, got {name!r}")
        description = data.get("description", "")
        if not isinstance(description, str) or len(description) > MAX_DESCRIPTION:
            raise StudyError("description", f"a string of at most {MAX_DESCRIPTION} characters")
        envs = _names(data, "envs", tuple(ENV_SPECS))
        methods = _names(data, "methods", METHODS)
        seeds = _seeds(data)
        train = _section(data, "train")
        _fields(train, "train", TrainConfig)
        overrides = _section(data, "method_overrides")
        for method, values in overrides.items():
            if method not in methods:
                raise StudyError(
                    f"method_overrides.{method}", f"not one of the study's methods {list(methods)}"
                )
            if not isinstance(values, dict):
                raise StudyError(f"method_overrides.{method}", "must be an object")
            _fields(values, f"method_overrides.{method}", TrainConfig)
        evaluate = _section(data, "evaluate")
        _fields(evaluate, "evaluate", EvalSpec, own_herd="cross_validation.self")
        cross = _cross(data, methods)
        gap_curve = _gap_curve(data)
        report = _section(data, "report")
        _known(report, REPORT_KEYS, "report.")
        interval = report.get("interval", "student-t")
        if interval not in INTERVALS:
            raise StudyError("report.interval", f"one of {list(INTERVALS)}, got {interval!r}")
        primary = _primary(report, envs, methods)
        spec = cls(
            name=name,
            envs=envs,
            methods=methods,
            seeds=seeds,
            train=train,
            method_overrides={m: dict(v) for m, v in overrides.items()},
            evaluate=evaluate,
            cross_validation=cross,
            interval=interval,
            description=description,
            herd_gap_curve=gap_curve,
            primary=primary,
        )
        spec.validate()
        return spec

    def validate(self) -> StudySpec:
        """Every run's TrainConfig (one per env and method) and both EvalSpecs, their errors
        mapped to the spec's paths."""
        for i, env in enumerate(self.envs):
            for j, method in enumerate(self.methods):
                try:
                    self.train_config(env, method, self.seeds[0])
                except ConfigError as exc:
                    raise StudyError(self._train_path(exc.field, i, j), exc.message) from None
        try:
            EvalSpec.from_dict(self.evaluate_values())
        except SpecError as exc:
            path = "cross_validation.self" if exc.key == "own_herd" else f"evaluate.{exc.key}"
            raise StudyError(path, exc.message) from None
        try:
            EvalSpec.from_dict(self.cross_values())
        except SpecError as exc:
            inner = exc.key in self.cross_validation.evaluate or exc.key in CROSS_DEFAULTS
            path = f"cross_validation.evaluate.{exc.key}" if inner else f"evaluate.{exc.key}"
            raise StudyError(path, exc.message) from None
        self._validate_gap_curve()
        return self

    def _validate_gap_curve(self) -> None:
        """Each point a checkpoint every herd run keeps, before its last; a gap evaluation
        with a worst-adversary test (the gap's other side)."""
        over = self.herd_gap_curve.evaluate
        try:
            gap = EvalSpec.from_dict(self.gap_values())
        except SpecError as exc:
            inner = exc.key in over or exc.key in GAP_DEFAULTS
            path = f"herd_gap_curve.evaluate.{exc.key}" if inner else f"evaluate.{exc.key}"
            raise StudyError(path, exc.message) from None
        if not self.herd_gap_curve.iterations:
            return
        for method in (m for m in self.methods if m != "none"):
            for env in self.envs:
                c = self.train_config(env, method, self.seeds[0])
                for i, at in enumerate(self.herd_gap_curve.iterations):
                    if at >= c.iterations or at % c.checkpoint_interval:
                        raise StudyError(
                            f"herd_gap_curve.iterations[{i}]",
                            f"{at} is not an earlier checkpoint of {method}'s runs on {env}: "
                            f"a multiple of checkpoint_interval {c.checkpoint_interval} below "
                            f"iterations {c.iterations}",
                        )
        if gap.worst_adversary_seeds < 1:
            where = "herd_gap_curve.evaluate" if "worst_adversary_seeds" in over else "evaluate"
            raise StudyError(
                f"{where}.worst_adversary_seeds",
                "must be at least 1 for herd_gap_curve: the gap needs a worst-adversary test",
            )

    def _train_path(self, name: str, env_index: int, method_index: int) -> str:
        method = self.methods[method_index]
        if name in self.method_overrides.get(method, {}):
            return f"method_overrides.{method}.{name}"
        if name == "env_id":
            return f"envs[{env_index}]"
        if name == "method":
            return f"methods[{method_index}]"
        if name in self.train or len(self.methods) == 1:
            return f"train.{name}"
        return f"train.{name} (method {method})"


def _known(data: dict[str, Any], keys: tuple[str, ...], prefix: str) -> None:
    for key in data:
        if key not in keys:
            raise StudyError(f"{prefix}{key}", f"unknown key; one of {list(keys)}")


def _section(data: dict[str, Any], key: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise StudyError(key, f"must be an object, got {value!r}")
    return dict(value)


def _names(data: dict[str, Any], key: str, choices: tuple[str, ...]) -> tuple[str, ...]:
    if key not in data:
        raise StudyError(key, "required")
    _subset(data[key], list(choices), key, key[:-1])
    return tuple(data[key])


def _seeds(data: dict[str, Any]) -> tuple[int, ...]:
    if "seeds" not in data:
        raise StudyError("seeds", "required")
    value = data["seeds"]
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_SEEDS:
        raise StudyError("seeds", f"must be a list of 1 to {MAX_SEEDS} seeds, got {value!r}")
    for i, seed in enumerate(value):
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise StudyError(f"seeds[{i}]", f"must be an integer between 0 and {MAX_SEED}")
        if seed in value[:i]:
            raise StudyError(f"seeds[{i}]", f"{seed} given twice")
    return tuple(value)


def _fields(values: dict[str, Any], path: str, cls: type, **set_elsewhere: str) -> None:
    """Only the API's fields of `cls`; the study's own and the runner's are refused."""
    api = api_fields(cls)
    for key in values:
        where = path
        if cls is TrainConfig and key in SET_BY_STUDY:
            raise StudyError(f"{where}.{key}", f"set by the study's {SET_BY_STUDY[key]}")
        if key in set_elsewhere:
            raise StudyError(f"{where}.{key}", f"set by {set_elsewhere[key]}")
        if key not in api:
            known = {o.name for o in options(cls)}
            if key in known:
                raise StudyError(f"{where}.{key}", "chosen by the runner, not the study")
            raise StudyError(f"{where}.{key}", f"unknown field; one of {sorted(api)}")


def _cross(data: dict[str, Any], methods: tuple[str, ...]) -> CrossValidation:
    section = _section(data, "cross_validation")
    _known(section, CROSS_KEYS, "cross_validation.")
    with_herd = tuple(m for m in methods if m != "none")
    chosen = section.get("methods", list(with_herd))
    if not isinstance(chosen, list):
        raise StudyError("cross_validation.methods", f"must be a list, got {chosen!r}")
    for i, m in enumerate(chosen):
        if m not in with_herd:
            raise StudyError(
                f"cross_validation.methods[{i}]",
                f"{m!r} is not one of the study's methods with a herd {list(with_herd)}",
            )
        if m in chosen[:i]:
            raise StudyError(f"cross_validation.methods[{i}]", f"{m!r} given twice")
    self_ = section.get("self", True)
    if not isinstance(self_, bool):
        raise StudyError("cross_validation.self", f"must be true or false, got {self_!r}")
    evaluate = section.get("evaluate", {})
    if not isinstance(evaluate, dict):
        raise StudyError("cross_validation.evaluate", "must be an object")
    own = {"own_herd": "cross_validation.self"}
    _fields(evaluate, "cross_validation.evaluate", EvalSpec, **own)
    return CrossValidation(tuple(chosen), self_, dict(evaluate))


def _gap_curve(data: dict[str, Any]) -> HerdGapCurve:
    section = _section(data, "herd_gap_curve")
    _known(section, GAP_KEYS, "herd_gap_curve.")
    points = section.get("iterations", [])
    if not isinstance(points, list):
        raise StudyError("herd_gap_curve.iterations", f"must be a list, got {points!r}")
    for i, at in enumerate(points):
        if isinstance(at, bool) or not isinstance(at, int) or at < 1:
            raise StudyError(f"herd_gap_curve.iterations[{i}]", f"a positive integer, got {at!r}")
        if at in points[:i]:
            raise StudyError(f"herd_gap_curve.iterations[{i}]", f"{at} given twice")
    evaluate = section.get("evaluate", {})
    if not isinstance(evaluate, dict):
        raise StudyError("herd_gap_curve.evaluate", "must be an object")
    _fields(evaluate, "herd_gap_curve.evaluate", EvalSpec, own_herd="herd_gap_curve (always)")
    return HerdGapCurve(tuple(points), dict(evaluate))


def _primary(
    report: dict[str, Any], envs: tuple[str, ...], methods: tuple[str, ...]
) -> PrimaryEndpoints | None:
    """report.primary, validated against the study's envs and methods (None: not declared)."""
    if "primary" not in report:
        return None
    section = report["primary"]
    if not isinstance(section, dict):
        raise StudyError("report.primary", f"must be an object, got {section!r}")
    _known(section, PRIMARY_KEYS, "report.primary.")
    choices = {"measure": MEASURES, "against": AGAINST, "correction": CORRECTIONS}
    for key, allowed in choices.items():
        if key in section and section[key] not in allowed:
            raise StudyError(
                f"report.primary.{key}", f"one of {list(allowed)}, got {section[key]!r}"
            )
    reference = section.get("reference", "rolah")
    if reference not in methods:
        raise StudyError("report.primary.reference", f"{reference!r} is not a study method")
    others = section.get("methods", [m for m in methods if m != reference])
    _subset(others, [m for m in methods if m != reference], "report.primary.methods", "method")
    chosen_envs = section.get("envs", list(envs))
    _subset(chosen_envs, list(envs), "report.primary.envs", "env")
    alpha = section.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0.0 < alpha < 1.0:
        raise StudyError("report.primary.alpha", f"a number in (0, 1), got {alpha!r}")
    return PrimaryEndpoints(
        measure=section.get("measure", "retention"),
        against=section.get("against", "worst_case"),
        reference=reference,
        methods=tuple(others),
        envs=tuple(chosen_envs),
        correction=section.get("correction", "holm-study"),
        alpha=float(alpha),
    )


def _subset(value: Any, allowed: list[str], path: str, noun: str) -> None:
    """A non-empty list of distinct names from `allowed`, or a StudyError naming the item."""
    if not isinstance(value, list) or not value:
        raise StudyError(path, f"must be a non-empty list, got {value!r}")
    for i, item in enumerate(value):
        if item not in allowed:
            raise StudyError(f"{path}[{i}]", f"unknown {noun} {item!r}; one of {allowed}")
        if item in value[:i]:
            raise StudyError(f"{path}[{i}]", f"{item!r} given twice")
