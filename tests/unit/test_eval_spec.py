"""Evaluation specs: the grid syntax, spec validation, and CLI errors that name the flag."""

from __future__ import annotations

from pathlib import Path

import pytest

from worker.rl import cli_evaluate, cli_report
from worker.rl.eval_spec import EvalSpec, SpecError, parse_grid


def test_the_default_grid_is_the_papers_11_by_11() -> None:
    grid = EvalSpec().grid
    assert grid is not None and grid.shape == (11, 11)
    assert grid.mass[0] == 0.5 and grid.mass[5] == 1.0 and grid.mass[-1] == 1.5
    assert grid.friction == grid.mass and grid.mass_body is None


def test_grid_axes_body_and_defaults() -> None:
    grid = parse_grid("friction=0.5:1.5:3,mass=2,mass-body=torso")
    assert grid is not None
    assert grid.mass == (2.0,) and grid.friction == (0.5, 1.0, 1.5) and grid.mass_body == "torso"
    assert grid.cells() == [(2.0, 0.5), (2.0, 1.0), (2.0, 1.5)]
    only_mass = parse_grid("mass=0.5:1.0:2")
    assert only_mass is not None and only_mass.friction == (1.0,)
    assert parse_grid("none") is None and parse_grid("") is None


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("mass=0.5:1.5", "LO:HI:STEPS"),
        ("mass=a:b:3", "LO:HI:STEPS"),
        ("mass=0.5:1.5:0", "steps"),
        ("mass=0.5:1.5:1", "lo == hi"),
        ("mass=-1:1:3", "(0, 100]"),
        ("mass=0.5:1.5:3,mass=1", "twice"),
        ("gravity=1", "unknown key"),
        ("mass", "KEY=VALUE"),
        ("mass=0.5:1.5:101,friction=0.5:1.5:101", "at most"),
    ],
)
def test_grid_errors_say_what_is_wrong(text: str, needle: str) -> None:
    with pytest.raises(SpecError) as err:
        parse_grid(text)
    assert err.value.key == "grid" and needle in err.value.message


@pytest.mark.parametrize(
    ("spec", "key"),
    [
        ({"episodes": 0}, "episodes"),
        ({"episodes": "5"}, "episodes"),
        ({"noise": -0.1}, "noise"),
        ({"random_adversary": 1}, "random_adversary"),
        ({"worst_adversary_seeds": 65}, "worst_adversary_seeds"),
        ({"worst_adversary_iterations": 0}, "worst_adversary_iterations"),
        ({"normalization": "max"}, "normalization"),
        ({"num_procs": -1}, "num_procs"),
        ({"grid": 3}, "grid"),
        ({"cross_herd": 3}, "cross_herd"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_spec_errors_name_the_key(spec: dict[str, object], key: str) -> None:
    with pytest.raises(SpecError) as err:
        EvalSpec.from_dict(spec)
    assert err.value.key == key


def test_spec_defaults_follow_the_job_contract() -> None:
    spec = EvalSpec.from_dict({})
    assert (spec.episodes, spec.noise, spec.random_adversary) == (5, 0.1, True)
    assert (spec.worst_adversary_seeds, spec.normalization, spec.num_procs) == (0, "reference", 1)
    assert spec.cross_herd is None


def _error(main, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "flag"),
    [
        (["--grid", "mass=0.5:1.5"], "--grid"),
        (["--episodes", "0"], "--episodes"),
        (["--episodes", "five"], "--episodes"),
        (["--noise", "-1"], "--noise"),
        (["--worst-adversary-seeds", "-2"], "--worst-adversary-seeds"),
        (["--worst-adversary-iterations", "0"], "--worst-adversary-iterations"),
        (["--normalization", "max"], "--normalization"),
        (["--cross-herd", "/nonexistent.pt"], "--cross-herd"),
        (["--num-procs", "-1"], "--num-procs"),
    ],
)
def test_evaluate_cli_errors_name_the_flag(
    flags: list[str], flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ck = tmp_path / "ck.pt"
    ck.write_bytes(b"x")
    err = _error(cli_evaluate.main, [str(ck), "--out", str(tmp_path / "o"), *flags], capsys)
    assert flag in err


def test_evaluate_cli_names_a_bad_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "o")
    assert "CHECKPOINT: no such file" in _error(
        cli_evaluate.main, ["/nope.pt", "--out", out], capsys
    )
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    err = _error(cli_evaluate.main, [str(junk), "--out", out, "--grid", "none"], capsys)
    assert "CHECKPOINT:" in err and "not a loadable checkpoint" in err


def test_report_cli_errors_name_the_input_or_flag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ["--out", str(tmp_path / "r")]
    assert "RUN_OR_CHECKPOINT" in _error(cli_report.main, [str(tmp_path / "missing"), *out], capsys)
    (tmp_path / "empty").mkdir()
    assert "neither an evaluation" in _error(
        cli_report.main, [str(tmp_path / "empty"), *out], capsys
    )
    assert "--episodes" in _error(cli_report.main, [str(tmp_path), "--episodes", "0", *out], capsys)


@pytest.fixture(scope="module")
def untrained(tmp_path_factory: pytest.TempPathFactory) -> str:
    from tests.helpers.configs import tiny_config
    from worker.rl.trainer import HerdTrainer

    path = tmp_path_factory.mktemp("ck") / "iter-000000.pt"
    config = tiny_config("rarl", horizon=40)
    with HerdTrainer(config) as trainer:
        trainer.save_checkpoint(str(path))
    return str(path)


def test_evaluate_cli_writes_results_and_pngs(
    untrained: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    argv = [untrained, "--grid", "mass=0.5:1.5:2,friction=1", "--episodes", "2", "--out", str(out)]
    assert cli_evaluate.main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "none" in printed and "random_adversary" in printed and "grid 1x2" in printed
    assert {p.name for p in out.iterdir()} == {"results.json", "heatmap.png", "histogram.png"}


def test_an_unknown_mass_body_names_the_grid_flag(
    untrained: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [untrained, "--grid", "mass=0.5:1.5:2,mass-body=wing", "--out", str(tmp_path)]
    err = _error(cli_evaluate.main, argv, capsys)
    assert "--grid: mass-body: unknown body 'wing'" in err
