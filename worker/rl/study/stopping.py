"""Stopping a study runner with a signal, losing no finished iteration.

SIGTERM or SIGINT during `run_study` (worker/rl/study/local.py) sets STOP: no step starts
any more, and a running train (its own or a replacement) stops at the end of its current
iteration with a checkpoint there (cli_train.train_loop's `should_stop`), so the next
sitting resumes from that iteration, not from the last checkpoint_interval one. A running
evaluation cannot resume (it writes its results only at its end): it runs to its end. The
signal reaches the steps' subprocesses (--jobs above 1) too. A second signal ends the
process at once, as without this module (an evaluation then starts over next time).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
from collections.abc import Iterator
from types import FrameType

STOP = threading.Event()
STOPPED_RC = 75
"""A step subprocess's exit status when it stopped on STOP (EX_TEMPFAIL: try again)."""
SIGNALS = (signal.SIGTERM, signal.SIGINT)
CHILDREN: set[subprocess.Popen[bytes]] = set()
"""The step subprocesses running now, to pass a signal on to."""


class StepStopped(RuntimeError):
    """A step ended early on STOP: it is not finished and runs again next time (a train
    from the checkpoint of its last iteration)."""


def _on_signal(signum: int, _frame: FrameType | None) -> None:
    for child in list(CHILDREN):
        with contextlib.suppress(ProcessLookupError):
            child.send_signal(signum)
    if STOP.is_set():  # the second: end now
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
    STOP.set()


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGTERM and SIGINT set STOP while inside (STOP cleared on entry); the handlers
    before are put back on exit. Off the main thread (where Python cannot install signal
    handlers) only STOP is cleared."""
    STOP.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {s: signal.signal(s, _on_signal) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
