"""Two runners sharing one study directory: each step is claimed before it runs.

A long study runs as several `rolah study run` processes on one directory, split by
--envs, --methods or --kinds, one per core. Their filters may overlap (a later, wider
filter meets a step the other runner has taken), and each runner reads which steps are
finished only when it starts. So `execute_step` (worker/rl/study/local.py) first claims
the step: an exclusive, non-blocking `flock` on locks/<step>.lock in the directory, held
while the step runs and let go by the kernel when its process ends however it ends (no
stale claim survives a killed runner). A step another runner holds raises StepBusy: this
runner leaves it, and the steps that need it, pending. A step another runner finished
since this one started raises StepDoneElsewhere: its record is kept as written (its wall
time is that runner's), and this runner counts it as already done and goes on to the
steps that need it.
"""

from __future__ import annotations

import contextlib
import fcntl
from collections.abc import Iterator
from pathlib import Path

BUSY_RC = 76
"""A step subprocess's exit status when another runner holds the step."""
DONE_ELSEWHERE_RC = 77
"""A step subprocess's exit status when another runner has finished the step."""


class StepBusy(RuntimeError):
    """Another runner is running the step now; it stays pending here."""


class StepDoneElsewhere(RuntimeError):
    """Another runner finished the step after this one read the directory."""


@contextlib.contextmanager
def claim(lock: Path, step_id: str) -> Iterator[None]:
    """Hold the step's claim while inside; StepBusy where another process holds it."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StepBusy(f"{step_id} is running in another runner ({lock})") from None
        yield


__all__ = ["BUSY_RC", "DONE_ELSEWHERE_RC", "StepBusy", "StepDoneElsewhere", "claim"]
