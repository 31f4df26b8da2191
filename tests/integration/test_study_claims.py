"""Two runners on one study directory (worker/rl/study/claims.py): a step another runner
holds stays pending here with the steps that need it, and a step another runner finished
since this one started keeps that runner's record. Real trains and evaluations."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.integration.test_study_run import FAST
from worker.rl.study import local
from worker.rl.study.claims import BUSY_RC, DONE_ELSEWHERE_RC, claim
from worker.rl.study.local import StudyDir, execute_step, run_study
from worker.rl.study.spec import StudySpec
from worker.rl.study.steps import Step, expand, topological_order

pytestmark = pytest.mark.no_database  # files and processes only: one pass

SPEC = StudySpec.from_dict({**FAST, "seeds": [0]})
RARL_TRAIN = "train/Hopper-v5/rarl/seed0"
ROLAH_TRAIN = "train/Hopper-v5/rolah/seed0"


def planned(step_id: str) -> Step:
    return next(s for s in topological_order(expand(SPEC)) if s.id == step_id)


@pytest.mark.slow  # about 15 s; CI runs it (-m "slow or not slow")
@pytest.mark.parametrize("jobs", [1, 2])
def test_a_step_another_runner_holds_stays_pending_with_what_needs_it(
    tmp_path: Path, jobs: int
) -> None:
    out = tmp_path / "study"
    sd = StudyDir(out)
    rarl = planned(RARL_TRAIN)
    with claim(sd.lock_path(rarl), rarl.id):  # the other runner, training RARL's run now
        held = run_study(SPEC, out, jobs=jobs, progress=False, report=False)
    assert held.busy == [RARL_TRAIN] and not held.failed
    assert sorted(held.ran) == ["evaluate/Hopper-v5/rolah/seed0", ROLAH_TRAIN]
    assert sorted(held.pending) == [
        "cross/Hopper-v5/rarl/seed0/rolah",
        "cross/Hopper-v5/rolah/seed0/rarl",
        "evaluate/Hopper-v5/rarl/seed0",
        RARL_TRAIN,
    ]
    assert not sd.finished(rarl)
    assert not list(sd.run_dir("Hopper-v5", "rarl", 0).glob("checkpoints/*.pt"))
    assert "4 pending (1 of them running in another runner)" in held.summary("fast", None)
    rest = run_study(SPEC, out, jobs=jobs, progress=False, report=False)  # let go: it runs
    assert rest.ran[0] == RARL_TRAIN and rest.done == rest.total == 6 and not rest.busy


def test_a_step_another_runner_finished_keeps_its_record(tmp_path: Path) -> None:
    """This runner read the directory before the other finished ROLAH's train: it counts
    that train as done, leaves its record (the other runner's wall time) as written, and
    runs the steps that need it."""
    out = tmp_path / "study"
    written: dict[str, bytes] = {}

    def other_runner(step: Step) -> None:
        if step.id == RARL_TRAIN:  # this runner's first step; ROLAH's train is next
            other = StudyDir(out)
            rolah = next(s for s in other.load_steps() if s.id == ROLAH_TRAIN)
            execute_step(other, rolah)
            written["record"] = other.record_path(rolah).read_bytes()

    outcome = run_study(SPEC, out, progress=False, report=False, on_finished=other_runner)
    assert ROLAH_TRAIN not in outcome.ran and outcome.already == 1
    assert outcome.done == outcome.total == 6 and len(outcome.ran) == 5
    sd = StudyDir(out)
    assert sd.record_path(planned(ROLAH_TRAIN)).read_bytes() == written["record"]
    assert sd.finished(planned("cross/Hopper-v5/rarl/seed0/rolah"))


def test_a_step_subprocess_says_busy_or_done_elsewhere_by_its_exit_status(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "study"
    run_study(SPEC, out, max_steps=1, progress=False, report=False)  # RARL's train only
    sd = StudyDir(out)
    rolah = planned(ROLAH_TRAIN)
    with claim(sd.lock_path(rolah), rolah.id):
        assert local.main([str(out), ROLAH_TRAIN]) == BUSY_RC
    assert "running in another runner" in capsys.readouterr().out
    assert not sd.finished(rolah)
    before = sd.record_path(planned(RARL_TRAIN)).read_bytes()
    assert local.main([str(out), RARL_TRAIN]) == DONE_ELSEWHERE_RC
    assert "finished by another runner" in capsys.readouterr().out
    assert sd.record_path(planned(RARL_TRAIN)).read_bytes() == before
