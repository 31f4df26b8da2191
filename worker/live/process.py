"""The live view in a child process, so rendering never holds the training process's GIL.

`LiveProcess` has LiveView's interface. The child (spawned, niced, one torch
thread, SIGINT ignored) runs the viser server and the renderer; the training
thread only sends each iteration's metrics and, every `render_every`
iterations, a copy of the agent and its worst adversary over a pipe. The child
exits when the pipe closes, so it never outlives the worker.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from worker.live.rollout import Snapshot
from worker.live.view import LiveOptions, returns_of, rollout_due

START_TIMEOUT_S = 120.0
NICE = 10


def _serve(conn: Connection, env_id: str, m: int, title: str, options: LiveOptions) -> None:
    """The child's main: a LiveView fed from the pipe until it closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(NICE)
    import torch

    import worker.live  # noqa: F401  (MUJOCO_GL before MuJoCo loads)
    from worker.live.view import LiveView

    torch.set_num_threads(1)
    view = LiveView(env_id, m, title, options)
    conn.send(("port", view.port))
    try:
        _loop(conn, view)
    finally:
        view.close()


def _loop(conn: Connection, view: Any) -> None:
    while True:
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError):
            return
        if kind == "iteration":
            view.submit(*payload)
        elif kind == "finish":
            out_dir, snapshot = payload
            files = view.finish(Path(out_dir), snapshot=snapshot)
            conn.send(("files", [str(f) for f in files]))
        else:
            return


class LiveProcess:
    """LiveView's interface, the view itself in a child process."""

    def __init__(self, env_id: str, m: int, title: str, options: LiveOptions | None = None):
        self.options = options or LiveOptions()
        self.conn, child = mp.get_context("spawn").Pipe()
        self.process = mp.get_context("spawn").Process(
            target=_serve,
            args=(child, env_id, m, title, self.options),
            daemon=True,
            name="rolah-live-view",
        )
        self.process.start()
        child.close()
        self.port: int | None = None
        self.sent = 0
        self.last_returns: list[float] = []

    def wait_port(self, timeout: float = START_TIMEOUT_S) -> int:
        """Block until the child reports its viser port."""
        if self.port is None:
            if not self.conn.poll(timeout):
                raise TimeoutError(f"the live view did not start within {timeout} s")
            kind, port = self.conn.recv()
            assert kind == "port", kind
            self.port = int(port)
        return self.port

    def poll_port(self) -> int | None:
        """The port once the child has reported it; never blocks (None if the child died)."""
        try:
            if self.port is None and self.conn.poll(0):
                return self.wait_port()
        except (EOFError, OSError):
            return None
        return self.port

    def on_iteration(self, metrics: dict[str, Any], trainer: Any) -> None:
        self.last_returns = returns_of(metrics)
        snapshot = None
        if rollout_due(metrics, self.sent, self.options):
            snapshot = Snapshot.of(trainer, self.last_returns)
            self.sent += 1
        self._send("iteration", (metrics, snapshot))

    def _send(self, kind: str, payload: Any) -> bool:
        try:
            self.conn.send((kind, payload))
            return True
        except (BrokenPipeError, OSError):
            return False

    def finish(
        self, out_dir: Path, trainer: Any | None = None, timeout: float = 90.0
    ) -> list[Path]:
        """The last rollout as rollout.mp4 and rollout.viser in out_dir (played first if none)."""
        self.wait_port()
        snapshot = Snapshot.of(trainer, self.last_returns) if trainer is not None else None
        if not self._send("finish", (str(out_dir), snapshot)):
            return []
        while self.conn.poll(timeout):
            kind, payload = self.conn.recv()
            if kind == "files":
                return [Path(p) for p in payload]
        return []

    def close(self, timeout: float = 3.0) -> None:
        """Ask the child to stop, then terminate and kill it if it does not, by its PID.

        A child still starting (no port yet) is terminated at once: a job being
        cancelled or stopped must not wait for its live view to boot.
        """
        if self.poll_port() is not None:
            self._send("close", None)
            self.process.join(timeout)
        self.conn.close()
        for stop in (self.process.terminate, self.process.kill):
            if self.process.is_alive():
                stop()
                self.process.join(5)

    def __enter__(self) -> LiveProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
