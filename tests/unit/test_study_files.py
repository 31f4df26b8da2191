"""Two runners sharing one study directory (split by --methods, docs/reproduction.md):
their writes of the same JSON file, and their seeding from the same committed export, must
not trip over each other. Real processes, racing on real files."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path
from typing import Any

from worker.rl.study.carry import seed_study
from worker.rl.study.local import _write_json

ROUNDS = 300


def _race(target: Any, args: list[tuple[Any, ...]]) -> None:
    """Run `target(*a, errors)` for each `a` in its own process, all at once; fail on any
    process's error."""
    errors: mp.Queue = mp.Queue()  # type: ignore[type-arg]
    procs = [mp.Process(target=target, args=(*a, errors)) for a in args]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0] * len(procs)
    assert errors.empty(), errors.get()


def _hammer(path: str, who: int, errors: mp.Queue) -> None:  # type: ignore[type-arg]
    try:
        for i in range(ROUNDS):
            _write_json(Path(path), {"who": who, "i": i, "pad": "x" * 2000})
    except Exception as e:  # reported to the parent, which asserts on it
        errors.put(repr(e))


def test_two_processes_writing_one_json_file_never_fail_or_tear(tmp_path: Path) -> None:
    target = tmp_path / "steps.json"
    _race(_hammer, [(str(target), 0), (str(target), 1)])
    last = json.loads(target.read_text())  # whole, from one writer's last round
    assert last["i"] == ROUNDS - 1 and last["who"] in (0, 1)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["steps.json"]  # no temp left


def _seed(src: str, dst: str, errors: mp.Queue) -> None:  # type: ignore[type-arg]
    try:
        seed_study(src, dst)
        for f in Path(dst).rglob("*.json"):
            json.loads(f.read_text())  # a file seen is a whole file
    except Exception as e:
        errors.put(repr(e))


def test_two_runners_seeding_one_directory_see_only_whole_files(tmp_path: Path) -> None:
    src, dst = tmp_path / "export", tmp_path / "runs"
    (src / "steps").mkdir(parents=True)
    _write_json(src / "steps.json", {"steps": list(range(20000))})
    for i in range(200):
        _write_json(src / "steps" / f"step-{i}.json", {"i": i, "pad": "y" * 5000})
    _race(_seed, [(str(src), str(dst))] * 2)
    copied = sorted(p.relative_to(dst) for p in dst.rglob("*") if p.is_file())
    assert copied == sorted(p.relative_to(src) for p in src.rglob("*") if p.is_file())
