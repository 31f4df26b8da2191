"""A test hook of `rolah worker`: pause at a chosen moment, so that a test (or the fault
campaign, benchmarks/fault_campaign.py) can signal the worker exactly there.

Off unless ROLAH_TEST_PAUSE_AT and ROLAH_TEST_PAUSE_FILE are both set. ROLAH_TEST_PAUSE_AT
is either
- a module (`matplotlib.ft2font`): pause inside that module's initialisation, at the first
  Python call it makes (for a C extension, from inside its C code); or
- MODULE:NAME[.NAME] (`server.jobqueue:finish`, `worker.rl.trainer:HerdTrainer._collect`):
  pause at the first call of that function or method, before it runs. The name is looked
  up on the module when it is imported (at once if it already is), so a caller that looks
  it up later (`jobqueue.finish`, a method, a `from` import made after) meets the pause.
Pausing writes ROLAH_TEST_PAUSE_FILE (the pid) and waits until the test removes it; once
per process.
"""

from __future__ import annotations

import functools
import importlib.abc
import importlib.machinery
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import FrameType, ModuleType
from typing import Any

PAUSE_AT, PAUSE_FILE = "ROLAH_TEST_PAUSE_AT", "ROLAH_TEST_PAUSE_FILE"


def install_test_pause(environ: Mapping[str, str] = os.environ) -> None:
    """Install the pause ROLAH_TEST_PAUSE_AT names (nothing if unset)."""
    name, marker = environ.get(PAUSE_AT), environ.get(PAUSE_FILE)
    if not (name and marker):
        return
    module, _, attr = name.partition(":")
    if attr and module in sys.modules:
        _pause_first_call(sys.modules[module], attr, Path(marker))
    else:
        sys.meta_path.insert(0, _PauseFinder(module, attr, Path(marker)))


def wait_while(marker: Path) -> None:
    """The pause itself: announce it in `marker`, then wait for the test to remove it."""
    marker.write_text(f"{os.getpid()}\n")
    while marker.exists():
        time.sleep(0.05)


def _pause_first_call(module: ModuleType, attr: str, marker: Path) -> None:
    *path, name = attr.split(".")
    owner: Any = functools.reduce(getattr, path, module)
    original: Callable[..., Any] = vars(owner)[name]

    @functools.wraps(original)
    def paused(*args: Any, **kwargs: Any) -> Any:
        setattr(owner, name, original)
        wait_while(marker)
        return original(*args, **kwargs)

    setattr(owner, name, paused)


class _PauseFinder(importlib.abc.MetaPathFinder):
    def __init__(self, name: str, attr: str, marker: Path) -> None:
        self.name, self.attr, self.marker = name, attr, marker

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
        if fullname != self.name:
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        run, attr, marker = spec.loader.exec_module, self.attr, self.marker

        def exec_module(module: ModuleType) -> None:
            if attr:
                run(module)
                _pause_first_call(module, attr, marker)
                return
            sys.setprofile(functools.partial(_pause_at_a_call, marker))
            try:
                run(module)
            finally:
                sys.setprofile(None)

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


def _pause_at_a_call(marker: Path, frame: FrameType, event: str, _arg: Any) -> None:
    if event != "call" or frame.f_code.co_filename.startswith("<frozen"):
        return  # the import machinery's own frames
    sys.setprofile(None)
    wait_while(marker)
