"""A study runner stopped by SIGTERM (worker/rl/study/stopping.py): a real `rolah study run`
process, a real signal; the train stops at the end of its iteration with a checkpoint
there, the rerun resumes from it, and the run is the uninterrupted one, iteration by
iteration."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.integration.test_study_run import SMOKE
from worker.rl.study.local import StudyDir, run_study
from worker.rl.study.spec import StudySpec
from worker.rl.study.stopping import STOPPED_RC

pytestmark = pytest.mark.no_database  # files and processes only: one pass

ROOT = Path(__file__).resolve().parents[2]
ITERATIONS = 30
SPEC: dict[str, Any] = {
    **SMOKE,
    "name": "stop",
    "methods": ["rolah"],
    "seeds": [0],
    "train": {**SMOKE["train"], "iterations": ITERATIONS, "checkpoint_interval": ITERATIONS},
    "cross_validation": {**SMOKE["cross_validation"], "methods": []},
}
"""One ROLAH train whose only planned checkpoint is its last: a stop in between must write
its own."""
LOGGED = ("iteration", "episode_return", "env_steps", "agent_steps", "worst_k")


def _metrics(run: Path) -> list[dict[str, Any]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [{k: json.loads(ln).get(k) for k in LOGGED} for ln in lines if ln.strip()]


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.is_file() else 0


@pytest.mark.slow  # about 20 s; CI runs it (-m "slow or not slow")
@pytest.mark.parametrize("jobs", [1, 2])
def test_sigterm_stops_a_train_at_its_iteration_and_the_rerun_is_the_same_run(
    tmp_path: Path, jobs: int
) -> None:
    spec_file = tmp_path / "stop.json"
    spec_file.write_text(json.dumps(SPEC))
    out = tmp_path / "study"
    command = [sys.executable, "-m", "worker.rl.cli_study", "run", str(spec_file)]
    command += ["--out", str(out), "--jobs", str(jobs), "--kinds", "train", "--no-progress"]
    runner = subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    run = out / "runs" / "Hopper-v5" / "rolah-seed0"
    deadline = time.monotonic() + 180
    while _lines(run / "metrics.jsonl") < 3 and runner.poll() is None:
        assert time.monotonic() < deadline, "no training iterations in 180 s"
        time.sleep(0.05)
    runner.send_signal(signal.SIGTERM)
    output, _ = runner.communicate(timeout=120)
    assert runner.returncode == STOPPED_RC, output
    assert "1 stopped by a signal (a rerun resumes them)" in output
    stopped_at = _lines(run / "metrics.jsonl")
    assert 3 <= stopped_at < ITERATIONS
    assert sorted(os.listdir(run / "checkpoints")) == [f"iter-{stopped_at:06d}.pt"]
    sd = StudyDir(out)
    train = next(s for s in sd.load_steps() if s.kind == "train")
    assert not sd.finished(train)

    again = run_study(StudySpec.from_dict(SPEC), out, progress=False, select=_trains)
    assert again.ran == [train.id] and not again.stopped
    record = sd.record(train)
    assert record is not None and record["resumed_from_iteration"] == stopped_at
    whole = tmp_path / "whole"
    run_study(StudySpec.from_dict(SPEC), whole, progress=False, select=_trains)
    assert _metrics(run) == _metrics(whole / "runs" / "Hopper-v5" / "rolah-seed0")


def _trains(step: Any) -> bool:
    return bool(step.kind == "train")
