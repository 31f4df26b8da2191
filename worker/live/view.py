"""One viser live view per running training job, on 127.0.0.1 and a free port.

The training thread calls `on_iteration(metrics, trainer)`: it queues the
metrics and, every `render_every` iterations, copies the agent and its worst
adversary. A background thread updates the panels and plays that rollout,
rendering 240 x 240 frames off-screen (shadows off) and streaming them to the
browser at `fps`, paced so the training loop keeps most of the CPU. The same
rollout becomes the 3D replay. `finish(out_dir)` writes the last rollout as
MP4 and as a `.viser` recording.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worker.live.panels import Curves, DiagnosticCurves, diagnostics_markdown, ranking_markdown
from worker.live.render import FrameRenderer, write_mp4
from worker.live.rollout import Recording, Snapshot, make_env, play
from worker.live.scene import ReplayScene

log = logging.getLogger("rolah.live")


class Closing(Exception):
    """The view is closing: abandon the rollout being played."""


@dataclass(frozen=True)
class LiveOptions:
    render_every: int = 5
    """Iterations between rollouts (a rollout still playing delays the next)."""
    size: int = 240
    steps: int = 150
    """Env steps per rollout at most."""
    fps: float = 20.0
    """Frames per second streamed to the browser (and of the MP4)."""


class LiveView:
    """A viser server with the herd ranking and diagnostics, curves, rollout frames and the
    3D replay."""

    def __init__(self, env_id: str, m: int, title: str, options: LiveOptions | None = None):
        import viser

        self.options = options or LiveOptions()
        self.server = viser.ViserServer(host="127.0.0.1", port=0, label=title, verbose=False)
        self.port = int(self.server.get_port())
        self.model = make_env_model(env_id)
        self._build_gui(title, m)
        self.scene = ReplayScene(self.server, self.model, self.options.fps)
        self.metrics: queue.Queue[dict[str, Any]] = queue.Queue()
        self.pending: Snapshot | None = None
        self.wake, self.stop, self.hurry = threading.Event(), threading.Event(), threading.Event()
        self.idle = threading.Event()
        self.last_rollout: Recording | None = None
        self.last_frames: list[np.ndarray] = []
        self.rollouts = 0
        self.threads = [
            threading.Thread(target=self._loop, name="live-view", daemon=True),
            threading.Thread(target=self.scene.run_player, args=(self.stop,), daemon=True),
        ]
        for t in self.threads:
            t.start()

    def _build_gui(self, title: str, m: int) -> None:
        gui = self.server.gui
        gui.add_markdown(f"### {title}")
        self.status = gui.add_markdown("waiting for the first iteration")
        self.curves = Curves(m)
        self.plot = gui.add_uplot(
            self.curves.data(),
            self.curves.series(),
            title="estimated returns",
            aspect=1.4,
            scales={"x": {"time": False}},
        )
        self.ranking = gui.add_markdown(ranking_markdown({"iteration": 0}))
        self.diagnostics = gui.add_markdown(diagnostics_markdown({"iteration": 0}))
        self.diagnostic_curves = DiagnosticCurves()
        self.diagnostic_plot = gui.add_uplot(
            self.diagnostic_curves.data(),
            self.diagnostic_curves.series(),
            title="herd diagnostics",
            aspect=2.0,
            scales={"x": {"time": False}},
        )
        self.frame_caption = gui.add_markdown("rollout: none yet")
        blank = np.full((self.options.size, self.options.size, 3), 235, np.uint8)
        self.frame = gui.add_image(blank, label="rollout", format="jpeg", jpeg_quality=80)

    # --- the training thread's side ------------------------------------------------------

    def on_iteration(self, metrics: dict[str, Any], trainer: Any) -> None:
        """Queue the metrics; copy the policies when a rollout is due and none is pending."""
        due = rollout_due(metrics, self.rollouts, self.options) and self.pending is None
        self.submit(metrics, Snapshot.of(trainer, returns_of(metrics)) if due else None)

    def submit(self, metrics: dict[str, Any], snapshot: Snapshot | None = None) -> None:
        """Queue the metrics and (when given) the policies of the next rollout."""
        self.metrics.put(metrics)
        if snapshot is not None:
            self.pending = snapshot
        self.wake.set()

    # --- the background thread --------------------------------------------------------------

    def _loop(self) -> None:
        renderer: FrameRenderer | None = None
        try:
            renderer = FrameRenderer(self.model, self.options.size)
            while not self.stop.is_set():
                self.wake.wait(0.5)
                self.wake.clear()
                self._drain()
                snapshot, self.pending = self.pending, None
                if snapshot is not None:
                    self.idle.clear()
                    self._show_rollout(snapshot, renderer)
                self.idle.set()
        except Closing:
            pass
        except Exception:  # the live view must never take the training job down
            log.exception("live view stopped")
        finally:
            self.idle.set()
            if renderer is not None:
                renderer.close()

    def _drain(self) -> None:
        latest = None
        while True:
            try:
                latest = self.metrics.get_nowait()
            except queue.Empty:
                break
            self.curves.add(latest)
            self.diagnostic_curves.add(latest)
        if latest is not None:
            self.plot.data = self.curves.data()
            self.ranking.content = ranking_markdown(latest)
            self.diagnostics.content = diagnostics_markdown(latest)
            self.diagnostic_plot.data = self.diagnostic_curves.data()
            self.status.content = f"iteration {latest.get('iteration')}: training"

    def _show_rollout(self, snapshot: Snapshot, renderer: FrameRenderer) -> None:
        frames: list[np.ndarray] = []
        period = 1.0 / self.options.fps
        who = (
            "no adversary"
            if snapshot.adversary_index is None
            else (f"adversary {snapshot.adversary_index} (worst)")
        )
        self.frame_caption.content = f"rollout: agent of iteration {snapshot.iteration} vs {who}"

        def stream(env: Any) -> None:
            start = time.perf_counter()
            frames.append(renderer.render(env.data))
            self.frame.image = frames[-1]
            self._drain()
            if self.stop.is_set():
                raise Closing()
            self.hurry.wait(max(0.0, period - (time.perf_counter() - start)))

        rollout = play(snapshot, self.options.steps, seed=snapshot.iteration, on_step=stream)
        self.last_rollout, self.last_frames = rollout, frames
        self.rollouts += 1
        self.scene.load(rollout)
        self.frame_caption.content += (
            f": {len(rollout) - 1} steps, return {rollout.total_return:.1f}"
        )

    # --- the end -------------------------------------------------------------------------------

    def finish(
        self,
        out_dir: Path,
        trainer: Any | None = None,
        snapshot: Snapshot | None = None,
        timeout: float = 60.0,
    ) -> list[Path]:
        """Write the last rollout as rollout.mp4 and rollout.viser; returns the files written.

        Without a rollout yet, plays one of `snapshot` (or of `trainer`) first.
        """
        if self.last_rollout is None and self.pending is None:
            if snapshot is None and trainer is not None:
                returns = list(self.curves.rows[-1][3:]) if self.curves.rows else []
                snapshot = Snapshot.of(trainer, [r for r in returns if np.isfinite(r)])
            self.pending = snapshot
            self.wake.set()
        self.hurry.set()  # no more pacing: the job is waiting
        deadline = time.monotonic() + timeout
        while self._busy() and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.last_rollout is None or not self.last_frames:
            return []
        out_dir.mkdir(parents=True, exist_ok=True)
        video = write_mp4(out_dir / "rollout.mp4", self.last_frames, self.options.fps)
        return [video, self.record(out_dir / "rollout.viser")]

    def _busy(self) -> bool:
        working = self.pending is not None or not self.idle.is_set()
        return working and self.threads[0].is_alive()

    def record(self, path: Path) -> Path:
        """The 3D replay of the last rollout as a .viser file the stock client plays."""
        self.scene.playing.clear()
        serializer = self.server.get_scene_serializer()
        self.scene.record(serializer)
        path.write_bytes(serializer.serialize())
        return path

    def close(self) -> None:
        self.stop.set()
        self.wake.set()
        for t in self.threads:
            t.join(timeout=10)
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def returns_of(metrics: dict[str, Any]) -> list[float]:
    return [float(r) for r in metrics.get("adversary_returns") or [] if r is not None]


def rollout_due(metrics: dict[str, Any], rollouts: int, options: LiveOptions) -> bool:
    """A rollout is due on the first call and every `render_every` iterations."""
    return rollouts == 0 or int(metrics.get("iteration", 0)) % options.render_every == 0


def make_env_model(env_id: str) -> Any:
    """The task's MjModel (nominal physics)."""
    from worker.rl.envs import build_model

    return build_model(env_id)


__all__ = ["LiveOptions", "LiveView", "make_env", "returns_of", "rollout_due"]
