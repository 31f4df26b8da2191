"""Off-screen MuJoCo rendering (EGL, else OSMesa; shadows and reflections off) and MP4 output.

MuJoCo picks its GL backend from MUJOCO_GL when first imported. A process
that imported MuJoCo without it (a test run, a notebook) gets GLFW, which
needs a display; `use_headless_gl` then swaps in the EGL or OSMesa context
class that `mujoco.Renderer` builds.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

HEADLESS = ("egl", "osmesa")


def use_headless_gl() -> str:
    """Make mujoco.Renderer use EGL (or OSMesa); returns the backend chosen."""
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    module = getattr(current, "__module__", "")
    for name in HEADLESS:
        if module.startswith(f"mujoco.{name}"):
            return name
    preferred = os.environ.get("MUJOCO_GL", "egl").lower()
    order = (
        [preferred, *[n for n in HEADLESS if n != preferred]] if preferred in HEADLESS else HEADLESS
    )
    errors = []
    for name in order:
        try:
            gl_context.GLContext = importlib.import_module(f"mujoco.{name}").GLContext
            return name
        except (ImportError, AttributeError, OSError) as e:
            errors.append(f"{name}: {e}")
    raise RuntimeError("no headless OpenGL backend: " + "; ".join(errors))


class FrameRenderer:
    """Renders MjData to RGB frames with a camera tracking one body; use in one thread only."""

    def __init__(self, model: mujoco.MjModel, size: int = 240, track_body: int = 1) -> None:
        use_headless_gl()
        self.renderer = mujoco.Renderer(model, size, size)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = track_body
        self.camera.distance = 3.5
        self.camera.elevation = -15.0
        self.camera.azimuth = 90.0

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self.renderer.update_scene(data, camera=self.camera)
        return np.asarray(self.renderer.render()).copy()

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_mp4(path: Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """H.264 MP4 through imageio-ffmpeg's bundled ffmpeg."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to encode")
    with imageio.get_writer(
        str(path), fps=fps, codec="libx264", macro_block_size=16, pixelformat="yuv420p"
    ) as writer:
        for frame in frames:
            writer.append_data(frame)  # type: ignore[attr-defined]
    return path
