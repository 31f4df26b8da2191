"""The 3D replay in viser's scene: the model's geoms as meshes, poses per frame, the force arrow.

viser has no capsule or plane primitive: capsules, cylinders, spheres,
ellipsoids and boxes are trimesh meshes, the floor a grid. MuJoCo enums are
compared through `mjtGeom(int(...))`; a raw numpy int never equals them.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import mujoco
import numpy as np
import trimesh

from worker.live.rollout import Recording

G = mujoco.mjtGeom
ARROW_SCALE = 0.05
"""Metres of arrow per newton of adversary force."""


def geom_mesh(model: mujoco.MjModel, i: int) -> trimesh.Trimesh | None:
    """A mesh of geom i in its own frame; None for planes and unsupported types."""
    kind, size = G(int(model.geom_type[i])), model.geom_size[i]
    if kind == G.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[12, 12])
    if kind == G.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=16)
    if kind == G.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    if kind == G.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size[:3])
        return mesh
    if kind == G.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * size[:3])
    if kind == G.mjGEOM_MESH:
        return mujoco_mesh(model, int(model.geom_dataid[i]))
    return None


def mujoco_mesh(model: mujoco.MjModel, mesh_id: int) -> trimesh.Trimesh:
    v0, nv = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    f0, nf = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    return trimesh.Trimesh(model.mesh_vert[v0 : v0 + nv], model.mesh_face[f0 : f0 + nf])


def geom_color(model: mujoco.MjModel, i: int) -> tuple[int, int, int]:
    rgba = model.geom_rgba[i]
    r, g, b = (int(255 * float(c)) for c in rgba[:3])
    return r, g, b


def visible_geoms(model: mujoco.MjModel) -> list[int]:
    """Geoms drawn by default (group < 3, not transparent), planes excluded."""
    return [
        i
        for i in range(model.ngeom)
        if model.geom_group[i] < 3
        and model.geom_rgba[i][3] > 0
        and G(int(model.geom_type[i])) != G.mjGEOM_PLANE
    ]


class ReplayScene:
    """A rollout as a 3D replay under /replay, with play, pause and a frame slider."""

    def __init__(self, server: Any, model: mujoco.MjModel, fps: float = 20.0) -> None:
        self.server, self.fps = server, fps
        self.rollout: Recording | None = None
        self.playing = threading.Event()
        self.lock = threading.Lock()
        server.scene.add_grid("/floor", width=40.0, height=4.0, cell_size=0.5, position=(0, 0, 0))
        self.geoms = visible_geoms(model)
        self.handles = [self._add_geom(model, i) for i in self.geoms]
        self.arrows: Any = None
        self._add_controls()
        server.initial_camera.position = (0.0, -4.5, 1.6)
        server.initial_camera.look_at = (0.0, 0.0, 0.8)

    def _add_geom(self, model: mujoco.MjModel, i: int) -> Any:
        mesh = geom_mesh(model, i)
        if mesh is None:
            return None
        return self.server.scene.add_mesh_simple(
            f"/replay/geom_{i}",
            mesh.vertices.astype(np.float32),
            mesh.faces.astype(np.uint32),
            color=geom_color(model, i),
            cast_shadow=False,
            receive_shadow=False,
        )

    def _add_controls(self) -> None:
        gui = self.server.gui
        with gui.add_folder("3D replay"):
            self.play_button = gui.add_button("Play")
            self.pause_button = gui.add_button("Pause")
            self.slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.play_button.on_click(lambda _: self.playing.set())
        self.pause_button.on_click(lambda _: self.playing.clear())
        self.slider.on_update(lambda _: self._on_slider())

    def _on_slider(self) -> None:
        if not self.playing.is_set():
            self.show_frame(int(self.slider.value))

    def load(self, rollout: Recording) -> None:
        """Replace the replayed rollout; shows its first frame."""
        with self.lock:
            self.rollout = rollout
        self.slider.max = max(1, len(rollout) - 1)
        self.slider.value = 0
        self.show_frame(0)

    def show_frame(self, t: int) -> None:
        with self.lock:
            rollout = self.rollout
            if rollout is None or not len(rollout):
                return
            t = min(max(t, 0), len(rollout) - 1)
            pos, quat = rollout.geom_pos[t], rollout.geom_quat[t]
            for i, handle in zip(self.geoms, self.handles, strict=True):
                if handle is not None:
                    handle.position, handle.wxyz = pos[i], quat[i]
            self._draw_force(rollout.body_pos[t], rollout.force[t])

    def _draw_force(self, at: np.ndarray, force: np.ndarray) -> None:
        points = np.stack([at, at + ARROW_SCALE * force], axis=1).astype(np.float32)
        if self.arrows is None:
            self.arrows = self.server.scene.add_arrows(
                "/replay/force",
                points,
                colors=(230, 40, 40),
                shaft_radius=0.02,
                head_radius=0.05,
                head_length=0.1,
            )
        else:
            self.arrows.points = points

    def step(self) -> None:
        """Advance one frame when playing (the live view's player thread calls this)."""
        rollout = self.rollout
        if not self.playing.is_set() or rollout is None or not len(rollout):
            return
        t = (int(self.slider.value) + 1) % len(rollout)
        self.slider.value = t
        self.show_frame(t)

    def record(self, serializer: Any) -> None:
        """Every frame of the rollout into a viser scene serializer, at its real-time pace."""
        rollout = self.rollout
        if rollout is None:
            return
        for t in range(len(rollout)):
            self.show_frame(t)
            serializer.insert_sleep(rollout.dt)

    def run_player(self, stop: threading.Event) -> None:
        while not stop.wait(1.0 / self.fps):
            self.step()
            if not self.playing.is_set():
                time.sleep(0.05)
