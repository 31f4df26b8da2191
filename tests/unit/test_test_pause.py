"""The worker's test hook (worker/test_pause.py) pauses at the first call of a named function
or method, imported later or already, and only there; the fault campaign relies on it."""

from __future__ import annotations

import importlib
import sys
import threading
from pathlib import Path

import pytest

from tests.helpers.service import wait_for
from worker.test_pause import install_test_pause

MODULE = """
calls = []
def work(x):
    calls.append(x)
    return x + 1
class Thing:
    def act(self, x):
        return work(x) * 10
"""


@pytest.fixture
def module(tmp_path: Path, request: pytest.FixtureRequest):
    name = f"pause_target_{request.node.name.split('[')[0][-20:]}"
    (tmp_path / f"{name}.py").write_text(MODULE)
    sys.path.insert(0, str(tmp_path))
    yield name
    sys.path.remove(str(tmp_path))
    sys.modules.pop(name, None)


def _call_in_thread(fn, *args):
    out: list[object] = []
    t = threading.Thread(target=lambda: out.append(fn(*args)), daemon=True)
    t.start()
    return t, out


@pytest.mark.parametrize("already_imported", [False, True])
def test_a_method_pauses_at_its_first_call_only(
    module: str, tmp_path: Path, already_imported: bool
) -> None:
    marker = tmp_path / "paused"
    if already_imported:
        importlib.import_module(module)
    install_test_pause(
        {"ROLAH_TEST_PAUSE_AT": f"{module}:Thing.act", "ROLAH_TEST_PAUSE_FILE": str(marker)}
    )
    mod = importlib.import_module(module)
    assert mod.work(1) == 2  # another function of the module: no pause
    t, out = _call_in_thread(mod.Thing().act, 4)
    wait_for(marker.exists, 30, "the pause")
    assert out == [] and mod.calls == [1]  # paused before the method ran
    marker.unlink()
    t.join(30)
    assert out == [50] and mod.calls == [1, 4]
    assert mod.Thing().act(0) == 10 and not marker.exists()  # once: no second pause


def test_a_function_imported_by_name_after_the_hook_pauses(module: str, tmp_path: Path) -> None:
    marker = tmp_path / "paused"
    install_test_pause(
        {"ROLAH_TEST_PAUSE_AT": f"{module}:work", "ROLAH_TEST_PAUSE_FILE": str(marker)}
    )
    work = importlib.import_module(module).work  # as `from MODULE import work` would bind it
    t, out = _call_in_thread(work, 1)
    wait_for(marker.exists, 30, "the pause")
    assert out == []
    marker.unlink()
    t.join(30)
    assert out == [2]


def test_unset_installs_nothing(module: str) -> None:
    before = list(sys.meta_path)
    install_test_pause({"ROLAH_TEST_PAUSE_AT": f"{module}:work"})  # no file: off
    install_test_pause({})
    assert sys.meta_path == before
