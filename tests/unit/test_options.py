"""Every option declared once (worker/rl/options.py) is reachable, and bounded, everywhere.

For each option of TrainConfig and EvalSpec: a flag of `rolah train` / `rolah
evaluate` that carries a non-default value into the config, a field of the
API's TrainSpec / EvalTests (and of /openapi.json, which the dashboard builds
its form from) with the same bounds, default and doc, and bad values refused
naming the option on all three (core, CLI, API). Also: validating a train
spec in the API process never loads MuJoCo.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from server.schemas import EvalTests, TrainSpec
from worker.rl import cli_evaluate, cli_train
from worker.rl.config import ConfigError, TrainConfig
from worker.rl.eval_spec import EvalSpec, SpecError, parse_grid
from worker.rl.options import Option, options, stored_values

ROOT = Path(__file__).resolve().parents[2]

KINDS: dict[str, tuple[type, type[BaseModel]]] = {
    "train": (TrainConfig, TrainSpec),
    "evaluate": (EvalSpec, EvalTests),
}

EXAMPLES: dict[str, Any] = {
    "adversary_bodies": ["thigh", "foot"],
    "cross_herd": "other/checkpoints/iter-000010.pt",
    "grid": "mass=1:2:3,friction=0.5",
}
"""A non-default value for the options whose value no bound gives."""


def _declared(kind: str, surface: str | None = None) -> list[tuple[str, Option]]:
    """(kind, option) of the options on a surface ("cli", "api"), or all."""
    cls = KINDS[kind][0]
    return [(kind, o) for o in options(cls) if surface is None or getattr(o, surface)]


CLI_OPTIONS = _declared("train", "cli") + _declared("evaluate", "cli")
API_OPTIONS = _declared("train", "api") + _declared("evaluate", "api")


def _id(param: tuple[str, Option]) -> str:
    return f"{param[0]}-{param[1].name}"


def other_value(o: Option) -> Any:
    """A valid value other than the default, in the users' form (JSON / flags)."""
    if o.name in EXAMPLES:
        return EXAMPLES[o.name]
    base, _, is_list = o.user_shape
    if o.choices is not None:
        return next(c for c in o.choices if c != o.default)
    if base is bool:
        return not o.default
    if is_list:
        return [o.low, o.high]
    assert o.low is not None and o.high is not None, f"{o.name}: give it an EXAMPLE"
    value = o.high if o.default != o.high else o.low
    return base(value)


def bad_values(o: Option) -> list[Any]:
    """Values the declaration refuses, in the users' form."""
    base, _, is_list = o.user_shape
    if o.choices is not None:
        return ["bogus"]
    bad: list[Any] = []
    if is_list:
        item = o.low if o.low is not None else "a"
        if o.max_items is not None:
            bad.append([item] * (o.max_items + 1))
        if o.min_items:
            bad.append([])
        if o.high is not None:
            bad.append([o.high + 1])
        if o.pattern is not None:
            bad.append(["../x"])
        return bad
    if base in (int, float):
        if o.low is not None:
            bad.append(base(o.low - 1))
        if o.high is not None:
            bad.append(base(o.high + 1))
    if base is str and o.pattern is not None:
        bad.append("../x")
    return bad


def wrong_types(o: Option) -> list[Any]:
    """Values of another JSON type than the option's (the API and the core refuse them)."""
    base, _, is_list = o.user_shape
    if is_list:
        return ["a", 1]
    wrong: dict[Any, list[Any]] = {
        bool: [1, "true"],
        int: ["1", True, 1.5],
        float: ["1", True],
        str: [1],
    }
    return wrong.get(base, [])


def _flag_argv(o: Option, value: Any) -> list[str]:
    if o.user_shape[0] is bool:
        return [o.cli_flag] if value != o.default else []
    text = ",".join(str(v) for v in value) if isinstance(value, list) else str(value)
    return [o.cli_flag, text]


def _stored(o: Option, value: Any) -> Any:
    if o.name == "grid":
        return parse_grid(value)
    return tuple(value) if isinstance(value, list) else value


def _cli_config(kind: str, argv: list[str]) -> Any:
    """The config (not validated) that `rolah train/evaluate ARGV` would run."""
    if kind == "train":
        args = cli_train.build_parser().parse_args([*argv, "--out", "x"])
        return cli_train.config_from_args(args)
    args = cli_evaluate.build_parser().parse_args(["ck.pt", *argv, "--out", "x"])
    return EvalSpec(**stored_values(EvalSpec, cli_evaluate.spec_from_args(args)))


# --- the command line -------------------------------------------------------------------


@pytest.mark.parametrize(("kind", "o"), CLI_OPTIONS, ids=map(_id, CLI_OPTIONS))
def test_every_option_has_a_flag_that_reaches_the_config(kind: str, o: Option) -> None:
    value = other_value(o)
    assert value != o.user_default
    config = _cli_config(kind, _flag_argv(o, value))
    assert getattr(config, o.name) == _stored(o, value)
    default = _cli_config(kind, [])
    assert getattr(default, o.name) == o.default, "without its flag, the default"


@pytest.mark.parametrize(("kind", "o"), CLI_OPTIONS, ids=map(_id, CLI_OPTIONS))
def test_every_flag_has_the_options_doc_as_help(kind: str, o: Option) -> None:
    parser = cli_train.build_parser() if kind == "train" else cli_evaluate.build_parser()
    (action,) = [a for a in parser._actions if o.cli_flag in a.option_strings]
    assert action.dest == o.name and action.help is not None
    assert action.help.startswith(o.doc.replace("%", "%%"))


def test_only_the_declared_exceptions_are_off_the_command_line() -> None:
    assert {o.name for o in options(TrainConfig) if not o.cli} == {"extra"}
    assert {o.name for o in options(EvalSpec) if not o.cli} == set()


FLAGS_BEFORE = {
    "train": "--env --method --optimizer --herd-size --worst-k --iterations --batch-size"
    " --adversary-batch-size --estimation-batch-size --envs-per-adversary --horizon"
    " --hidden-sizes --adversary-bodies --max-force --adv-fraction --max-kl --seed"
    " --checkpoint-interval --num-procs --out --resume --no-progress",
    "evaluate": "--grid --episodes --noise --no-random-adversary --worst-adversary-seeds"
    " --worst-adversary-iterations --worst-adversary-batch-size --cross-herd"
    " --normalization --force-bound --adversary-sample --horizon --seed --num-procs"
    " --out --no-progress",
}
"""The flags of `rolah train` and `rolah evaluate` before the options were derived."""


def test_the_existing_flags_keep_working() -> None:
    for kind, parser in (
        ("train", cli_train.build_parser()),
        ("evaluate", cli_evaluate.build_parser()),
    ):
        flags = {flag for action in parser._actions for flag in action.option_strings}
        assert set(FLAGS_BEFORE[kind].split()) <= flags, kind
    assert cli_train.flag_of("env_id") == "--env"
    assert cli_evaluate.flag_of("adversary_deterministic") == "--adversary-sample"
    assert cli_evaluate.flag_of("random_adversary") == "--no-random-adversary"


def test_feet_names_the_envs_feet() -> None:
    argv = ["--env", "Walker2d-v5", "--adversary", "custom", "--adversary-bodies", "feet"]
    config = cli_train.config_from_args(cli_train.build_parser().parse_args([*argv, "--out", "x"]))
    assert config.validate().adversary_bodies == ("foot", "foot_left")
    assert config.bodies == ("foot", "foot_left")


def test_presets_name_rarls_bodies_and_refuse_other_bodies() -> None:
    hopper, cheetah = TrainConfig().validate(), TrainConfig(env_id="HalfCheetah-v5").validate()
    assert hopper.adversary_setting() == {
        "preset": "rarl-paper",
        "bodies": ["foot"],
        "force_bound": 5.0,
    }
    assert cheetah.bodies == ("torso", "bfoot", "ffoot")
    assert TrainConfig(adversary="torso").bodies == ("torso",)
    with pytest.raises(ConfigError) as err:
        TrainConfig(adversary_bodies=("thigh",)).validate()
    assert err.value.field == "adversary_bodies"
    stored = TrainConfig(adversary="custom").to_dict()
    del stored["adversary"]  # a config written before the presets keeps its torso
    assert TrainConfig.from_dict(stored).bodies == ("torso",)


def _cli_error(kind: str, argv: list[str], tmp_path: Path, capsys: Any) -> str:
    if kind == "train":
        blocker = tmp_path / "run"
        blocker.write_text("")  # a value the CLI accepted fails at once, never trains
        call = [*argv, "--out", str(blocker)]
        main = cli_train.main
    else:
        ck = tmp_path / "ck.pt"
        ck.write_bytes(b"x")
        call = [str(ck), *argv, "--out", str(tmp_path / "ev")]
        main = cli_evaluate.main
    with pytest.raises(SystemExit) as exc:
        main(call)
    assert exc.value.code == 2
    last: str = capsys.readouterr().err.strip().splitlines()[-1]
    return last


CLI_BAD = [(k, o, v) for k, o in CLI_OPTIONS for v in bad_values(o)]


@pytest.mark.parametrize(
    ("kind", "o", "value"), CLI_BAD, ids=[f"{k}-{o.name}-{v!r}" for k, o, v in CLI_BAD]
)
def test_bad_values_are_refused_by_the_cli_naming_the_flag(
    kind: str, o: Option, value: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    last = _cli_error(kind, _flag_argv(o, value), tmp_path, capsys)
    assert f"error: {o.cli_flag}: " in last or f"error: argument {o.cli_flag}: " in last, last


CORE_BAD = [
    (k, o, v)
    for k, o in _declared("train") + _declared("evaluate")
    for v in [*bad_values(o), *wrong_types(o)]
]


@pytest.mark.parametrize(
    ("kind", "o", "value"), CORE_BAD, ids=[f"{k}-{o.name}-{v!r}" for k, o, v in CORE_BAD]
)
def test_bad_values_are_refused_by_the_core_naming_the_field(
    kind: str, o: Option, value: Any
) -> None:
    if kind == "train":
        with pytest.raises(ConfigError) as train_err:
            TrainConfig.from_dict({o.name: value}).validate()
        assert train_err.value.field == o.name
    else:
        with pytest.raises(SpecError) as eval_err:
            EvalSpec.from_dict({o.name: value})
        assert eval_err.value.key == o.name


# --- the REST API ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def openapi(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path_factory.mktemp("data"))
    schemas: dict[str, Any] = create_app(settings, run_reaper=False).openapi()["components"][
        "schemas"
    ]
    return schemas


@pytest.mark.parametrize("kind", KINDS)
def test_the_api_models_have_exactly_the_api_options_in_order(
    kind: str, openapi: dict[str, Any]
) -> None:
    cls, model = KINDS[kind]
    names = [o.name for o in options(cls) if o.api]
    assert list(model.model_fields) == names
    assert list(openapi[model.__name__]["properties"]) == names
    assert model.model_config.get("extra") == "forbid" and model.model_config.get("strict")
    hidden = {o.name for o in options(cls) if not o.api}
    assert hidden == ({"num_procs", "extra"} if kind == "train" else {"num_procs", "cross_herd"})


@pytest.mark.parametrize(("kind", "o"), API_OPTIONS, ids=map(_id, API_OPTIONS))
def test_every_option_is_an_api_field_with_the_same_bounds(
    kind: str, o: Option, openapi: dict[str, Any]
) -> None:
    model = KINDS[kind][1]
    prop = openapi[model.__name__]["properties"][o.name]
    assert prop["description"] == o.doc
    assert prop["default"] == o.user_default
    _, optional, is_list = o.user_shape
    t = next(a for a in prop["anyOf"] if a["type"] != "null") if optional else prop
    if is_list:
        assert t["type"] == "array"
        assert t.get("minItems") == (o.min_items or None)
        assert t.get("maxItems") == o.max_items
        t = t["items"]
    assert t.get("minimum") == o.low and t.get("maximum") == o.high
    assert t.get("enum") == (None if o.choices is None else list(o.choices))
    assert t.get("pattern") == o.pattern and t.get("maxLength") == o.max_length


@pytest.mark.parametrize(("kind", "o"), API_OPTIONS, ids=map(_id, API_OPTIONS))
def test_every_api_field_reaches_the_config(kind: str, o: Option) -> None:
    cls, model = KINDS[kind]
    value = other_value(o)
    # the JSON round trip: what a client sends, strictly validated
    dumped = model.model_validate_json(json.dumps({o.name: value})).model_dump()
    assert dumped[o.name] == value
    config = cls(**stored_values(cls, dumped))
    assert getattr(config, o.name) == _stored(o, value)


API_BAD = [(k, o, v) for k, o in API_OPTIONS for v in [*bad_values(o), *wrong_types(o)]]


@pytest.mark.parametrize(
    ("kind", "o", "value"), API_BAD, ids=[f"{k}-{o.name}-{v!r}" for k, o, v in API_BAD]
)
def test_bad_values_are_refused_by_the_api_naming_the_field(
    kind: str, o: Option, value: Any
) -> None:
    model = KINDS[kind][1]
    with pytest.raises(ValidationError) as err:
        model.model_validate_json(json.dumps({o.name: value}))
    assert {e["loc"][0] for e in err.value.errors()} == {o.name}


# --- the API process and MuJoCo ----------------------------------------------------------

NO_MUJOCO = """
import sys, tempfile
from pathlib import Path
from server.app import create_app
from server.settings import Settings
from server.schemas import EvalTests, TrainSpec
from server.specs import train_config, train_spec
from worker.rl.config import TrainConfig
from worker.rl.eval_spec import EvalSpec

app = create_app(Settings(data_dir=Path(tempfile.mkdtemp())), run_reaper=False)
app.openapi()
body = {"env_id": "Walker2d-v5", "adversary": "custom", "adversary_bodies": ["foot_left"]}
request = TrainSpec.model_validate(body)
spec = train_spec(request)
TrainConfig.from_dict({**spec, "num_procs": 1}).validate()
assert train_config(request).adversary_bodies == ("foot_left",)
EvalSpec.from_dict(EvalTests().model_dump())
print(sorted(m for m in sys.modules if m.split(".")[0] in ("mujoco", "gymnasium")))
"""


def test_the_api_process_validates_specs_without_loading_mujoco() -> None:
    out = subprocess.run(
        [sys.executable, "-c", NO_MUJOCO],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr
