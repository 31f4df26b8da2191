"""Study specs (worker/rl/study/spec.py) and their expansion into steps (steps.py): no runs."""

from __future__ import annotations

import copy
import json
import socket
from pathlib import Path
from typing import Any

import pytest

from worker.rl.cli_study import main as study_main
from worker.rl.study.spec import StudyError, StudySpec
from worker.rl.study.steps import Step, expand, plan, topological_order

ROOT = Path(__file__).resolve().parents[2]
STUDIES = ROOT / "studies"

BASE: dict[str, Any] = {
    "envs": ["Hopper-v5"],
    "methods": ["none", "rarl", "rap", "rolah"],
    "seeds": [0, 1],
    "train": {"herd_size": 2, "worst_k": 1, "iterations": 2, "hidden_sizes": [16, 16]},
    "evaluate": {"grid": "none", "episodes": 2},
}


def with_(**changes: Any) -> dict[str, Any]:
    spec = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        *parents, last = dotted.split("__")
        node = spec
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return spec


@pytest.mark.parametrize("name", ["smoke.json", "paper-table1.json"])
def test_shipped_studies_validate(name: str) -> None:
    spec = StudySpec.from_dict(json.loads((STUDIES / name).read_text()))
    assert topological_order(expand(spec))


def test_paper_study_has_the_appendix_settings() -> None:
    spec = StudySpec.from_dict(json.loads((STUDIES / "paper-table1.json").read_text()))
    assert spec.envs == ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
    assert spec.methods == ("none", "rarl", "rap", "rolah", "rolah-all")
    assert spec.seeds == tuple(range(10))
    c = spec.train_config("Walker2d-v5", "rolah", 3)
    assert (c.herd_size, c.worst_k, c.hidden_sizes, c.iterations) == (10, 3, (256, 256, 256), 500)
    assert (c.batch_size, c.adversary_batch_size, c.gamma, c.gae_lambda, c.max_kl) == (
        4000,
        4000,
        0.995,
        0.97,
        0.01,
    )
    assert (c.adversary, c.force_bound, c.optimizer) == ("rarl-paper", 5.0, "trpo")
    assert spec.train_config("Hopper-v5", "rarl", 0).n_adversaries == 1  # implied by rarl
    ev = spec.evaluate_values()
    assert ev["grid"] == "mass=0.5:1.5:11,friction=0.5:1.5:11"
    assert (ev["worst_adversary_seeds"], ev["noise"], ev["own_herd"]) == (10, 0.1, True)
    assert spec.cross_validation.methods == ("rarl", "rap", "rolah", "rolah-all")


BAD = [
    (with_(train__batch_size=0), "train.batch_size: must be between 1 and"),
    (with_(methods=["rolah", "rap", "foo"]), "methods[2]: unknown method 'foo'"),
    (with_(envs=["Hopper-v5", "Ant-v9"]), "envs[1]: unknown env 'Ant-v9'"),
    (with_(methods=["rolah", "rolah"]), "methods[1]: 'rolah' given twice"),
    (with_(seeds=[0, 0]), "seeds[1]: 0 given twice"),
    (with_(seeds=[0, -1]), "seeds[1]: must be an integer"),
    (with_(seeds=[]), "seeds: must be a list of 1 to"),
    ({k: v for k, v in BASE.items() if k != "envs"}, "envs: required"),
    (with_(train__seed=3), "train.seed: set by the study's seeds"),
    (with_(train__env_id="Hopper-v5"), "train.env_id: set by the study's envs"),
    (with_(train__num_procs=2), "train.num_procs: chosen by the runner"),
    (with_(train__herd=2), "train.herd: unknown field"),
    (with_(train__hidden_sizes=[16, 0]), "train.hidden_sizes: must be between 1 and"),
    (with_(train__worst_k=3), "train.worst_k: must be at most herd_size (2), got 3"),
    (with_(method_overrides__rap__herd_size=0), "method_overrides.rap.herd_size: at least 1"),
    (with_(method_overrides__ppo={}), "method_overrides.ppo: not one of the study's methods"),
    (with_(method_overrides__rap__gamma=2.0), "method_overrides.rap.gamma: must be between"),
    (with_(evaluate__grid="mass=bad"), "evaluate.grid: mass: expected LO:HI:STEPS"),
    (with_(evaluate__episodes=0), "evaluate.episodes: must be between 1 and"),
    (with_(evaluate__own_herd=False), "evaluate.own_herd: set by cross_validation.self"),
    (with_(evaluate__cross_herd="x.pt"), "evaluate.cross_herd: chosen by the runner"),
    (with_(cross_validation__methods=["none"]), "cross_validation.methods[0]: 'none' is not"),
    (with_(cross_validation__methods=["ppo"]), "cross_validation.methods[0]: 'ppo' is not"),
    (with_(cross_validation__self="yes"), "cross_validation.self: must be true or false"),
    (
        with_(cross_validation__evaluate__episodes=0),
        "cross_validation.evaluate.episodes: must be between 1 and",
    ),
    (with_(cross_validation__extra=1), "cross_validation.extra: unknown key"),
    (with_(report__interval="wald"), "report.interval: one of ['student-t', 'bootstrap']"),
    (with_(herd_gap_curve__iterations="100"), "herd_gap_curve.iterations: must be a list"),
    (with_(herd_gap_curve__iterations=[0]), "herd_gap_curve.iterations[0]: a positive integer"),
    (with_(herd_gap_curve__iterations=[1, 1]), "herd_gap_curve.iterations[1]: 1 given twice"),
    (
        with_(herd_gap_curve__iterations=[2]),
        "herd_gap_curve.iterations[0]: 2 is not an earlier checkpoint of rarl's runs",
    ),
    (
        with_(
            herd_gap_curve__iterations=[10, 5], train__iterations=20, train__checkpoint_interval=10
        ),
        "herd_gap_curve.iterations[1]: 5 is not an earlier checkpoint",
    ),
    (
        with_(herd_gap_curve__iterations=[1], train__checkpoint_interval=1),
        "evaluate.worst_adversary_seeds: must be at least 1 for herd_gap_curve",
    ),
    (
        with_(
            herd_gap_curve__iterations=[1],
            train__checkpoint_interval=1,
            evaluate__worst_adversary_seeds=2,
            herd_gap_curve__evaluate__worst_adversary_seeds=0,
        ),
        "herd_gap_curve.evaluate.worst_adversary_seeds: must be at least 1",
    ),
    (
        with_(herd_gap_curve__evaluate__episodes=0),
        "herd_gap_curve.evaluate.episodes: must be between 1 and",
    ),
    (
        with_(herd_gap_curve__evaluate__own_herd=False),
        "herd_gap_curve.evaluate.own_herd: set by herd_gap_curve",
    ),
    (with_(herd_gap_curve__every=1), "herd_gap_curve.every: unknown key"),
    (with_(trian={}), "trian: unknown key"),
    (with_(format="other"), "format: must be 'rolah-study'"),
    (with_(name="a b"), "name: must match"),
]


@pytest.mark.parametrize(("spec", "expected"), BAD, ids=[e.split(":")[0] for _, e in BAD])
def test_validation_names_the_field(spec: dict[str, Any], expected: str) -> None:
    with pytest.raises(StudyError) as info:
        StudySpec.from_dict(spec)
    assert str(info.value).startswith(expected), str(info.value)


def test_a_cross_field_error_on_a_default_names_the_method() -> None:
    spec = with_(train={"worst_k": 3, "herd_size": 2}, method_overrides={"rap": {"herd_size": 1}})
    with pytest.raises(StudyError) as info:
        StudySpec.from_dict(spec)
    assert info.value.path == "train.worst_k"  # given in train, wrong only for rap's override
    spec = with_(train={"herd_size": 2}, methods=["none", "rolah"])
    with pytest.raises(StudyError) as info:  # worst_k's default 3 > herd_size 2
        StudySpec.from_dict(spec)
    assert info.value.path == "train.worst_k (method rolah)"


def test_the_cli_refuses_a_bad_spec_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(with_(train__batch_size=0)))
    with pytest.raises(SystemExit) as info:
        study_main(["run", str(path), "--out", str(tmp_path / "out")])
    assert info.value.code == 2
    assert "train.batch_size: must be between 1 and" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_submit_names_an_unreachable_server_and_a_missing_token(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("ROLAH_TOKEN", raising=False)
    smoke = str(STUDIES / "smoke.json")
    missing = str(tmp_path / "no-token")
    assert study_main(["submit", smoke, "--token-file", missing]) == 1
    assert "--token-file: cannot read" in capsys.readouterr().err
    monkeypatch.setenv("ROLAH_TOKEN", "t" * 20)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert study_main(["submit", smoke, "--server", f"http://127.0.0.1:{port}"]) == 1
    assert "--server: cannot reach" in capsys.readouterr().err


def test_submit_refuses_a_bad_spec_before_sending(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(with_(seeds=[])))
    with pytest.raises(SystemExit) as info:
        study_main(["submit", str(path), "--server", "http://127.0.0.1:9"])
    assert info.value.code == 2 and "seeds" in capsys.readouterr().err


def test_per_method_overrides_apply_to_that_method_only() -> None:
    spec = StudySpec.from_dict(with_(method_overrides={"rap": {"batch_size": 500}}))
    assert spec.train_config("Hopper-v5", "rap", 0).batch_size == 500
    assert spec.train_config("Hopper-v5", "rolah", 0).batch_size == 4000


# -- expansion ----------------------------------------------------------------------------

SIX = with_(envs=["Hopper-v5", "Walker2d-v5"], methods=["none", "rarl", "rolah"])


def test_expansion_of_two_envs_three_methods_two_seeds() -> None:
    spec = StudySpec.from_dict(SIX)
    steps = expand(spec)
    by_id = {s.id: s for s in steps}
    assert len(by_id) == len(steps)
    kinds = [s.kind for s in steps]
    # 2 x 3 x 2 trains and evaluations; per env and seed: none faces rarl's and rolah's
    # herds, rarl rolah's, rolah rarl's: 4 cross steps x 4
    assert (kinds.count("train"), kinds.count("evaluate"), kinds.count("cross")) == (12, 12, 16)
    for env in spec.envs:
        for m in spec.methods:
            for seed in spec.seeds:
                train = by_id[f"train/{env}/{m}/seed{seed}"]
                assert train.needs == ()
                assert train.config["env_id"] == env and train.config["seed"] == seed
                ev = by_id[f"evaluate/{env}/{m}/seed{seed}"]
                assert ev.needs == (train.id,)
                sources = [s for s in ("rarl", "rolah") if s != m]
                for source in sources:
                    cross = by_id[f"cross/{env}/{m}/seed{seed}/{source}"]
                    assert cross.needs == (train.id, f"train/{env}/{source}/seed{seed}")
                    assert cross.source == source
                    assert cross.config["grid"] == "none" and cross.config["own_herd"] is False
                assert f"cross/{env}/{m}/seed{seed}/{m}" not in by_id
    assert by_id["evaluate/Hopper-v5/rolah/seed0"].config["own_herd"] is True
    assert "cross/Hopper-v5/rolah/seed0/none" not in by_id  # none has no herd
    position = {s.id: i for i, s in enumerate(topological_order(steps))}
    for s in steps:
        assert all(position[n] < position[s.id] for n in s.needs)
    assert [s.id for s in topological_order(steps)] == [s.id for s in steps]  # already ordered


def test_ids_and_digests_are_stable_and_extensible() -> None:
    first = {s.id: s.digest for s in expand(StudySpec.from_dict(SIX))}
    again = {s.id: s.digest for s in expand(StudySpec.from_dict(copy.deepcopy(SIX)))}
    assert first == again
    more = {s.id: s.digest for s in expand(StudySpec.from_dict({**SIX, "seeds": [0, 1, 2]}))}
    assert {k: more[k] for k in first} == first  # a new seed adds steps, keeps the others
    assert len(more) == len(first) * 3 // 2
    changed = copy.deepcopy(SIX)
    changed["train"]["iterations"] = 3
    other = {s.id: s.digest for s in expand(StudySpec.from_dict(changed))}
    assert all(other[k] != first[k] for k in first)  # every step depends on a train


def test_steps_round_trip_as_json() -> None:
    data = json.loads(json.dumps(plan(StudySpec.from_dict(SIX))))
    steps = [Step.from_dict(d) for d in data["steps"]]
    assert [s.to_dict() for s in steps] == data["steps"]
    assert StudySpec.from_dict(data["spec"]).to_dict() == data["spec"]


def test_topological_order_refuses_cycles_and_unknown_steps() -> None:
    a = Step("a", "train", "Hopper-v5", "rolah", 0, {}, needs=("b",))
    b = Step("b", "train", "Hopper-v5", "rolah", 0, {}, needs=("a",))
    with pytest.raises(ValueError, match="cycle"):
        topological_order([a, b])
    with pytest.raises(ValueError, match="not a step"):
        topological_order([a])
    c = Step("c", "train", "Hopper-v5", "rolah", 0, {})
    assert [s.id for s in topological_order([Step("d", "x", "", "", 0, {}, ("c",)), c])] == [
        "c",
        "d",
    ]


GAPS = with_(
    train__iterations=30,
    train__checkpoint_interval=10,
    evaluate__worst_adversary_seeds=10,
    herd_gap_curve={"iterations": [20, 10], "evaluate": {"worst_adversary_seeds": 3}},
)


def test_herd_gap_points_expand_per_herd_run_and_keep_the_other_steps_digests() -> None:
    spec = StudySpec.from_dict(GAPS)
    steps = expand(spec)
    gaps = [s for s in steps if s.kind == "gap"]
    assert [s.id for s in gaps if s.seed == 0][:2] == [
        "gap/Hopper-v5/rarl/seed0/iter10",
        "gap/Hopper-v5/rarl/seed0/iter20",
    ]  # sorted by iteration; every method with a herd, none without
    assert {s.method for s in gaps} == {"rarl", "rap", "rolah"}
    assert len(gaps) == 3 * 2 * 2
    for g in gaps:
        assert g.needs == (f"train/Hopper-v5/{g.method}/seed{g.seed}",)
        assert g.config["own_herd"] is True and g.config["worst_adversary_seeds"] == 3
        assert (g.config["grid"], g.config["noise"], g.config["random_adversary"]) == (
            "none",
            0.0,
            False,
        )
    assert len({g.digest for g in gaps}) == len(gaps)  # the iteration is in the digest
    without = {s.id: s.digest for s in expand(StudySpec.from_dict({**GAPS, "herd_gap_curve": {}}))}
    assert {s.id: s.digest for s in steps if s.kind != "gap"} == without
    round_trip = [Step.from_dict(json.loads(json.dumps(s.to_dict()))) for s in steps]
    assert round_trip == steps
    assert spec.to_dict()["herd_gap_curve"] == {
        "iterations": [20, 10],
        "evaluate": {"worst_adversary_seeds": 3},
    }
    # evaluations and crosses come before any step of the next seed; gaps before crosses
    order = [s.kind for s in steps if s.seed == 0]
    assert order.index("gap") > max(i for i, k in enumerate(order) if k == "evaluate")
    assert order.index("cross") > max(i for i, k in enumerate(order) if k == "gap")
