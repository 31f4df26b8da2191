"""The live view: herd ranking and diagnostics, curves, the 3D scene's meshes, rollouts,
rendering, artifacts."""

from __future__ import annotations

import re
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from tests.helpers.configs import tiny_config
from worker.live.panels import Curves, DiagnosticCurves, diagnostics_markdown, ranking_markdown
from worker.live.render import FrameRenderer, use_headless_gl, write_mp4
from worker.live.rollout import Snapshot, play
from worker.live.scene import geom_mesh, visible_geoms
from worker.live.view import LiveOptions, LiveView
from worker.rl.envs import build_model
from worker.rl.trainer import HerdTrainer

pytestmark = pytest.mark.no_database  # files and processes only: one pass

TINY = tiny_config(herd_size=3, iterations=3, checkpoint_interval=10)


@pytest.fixture(scope="module")
def trainer() -> Iterator[HerdTrainer]:
    with HerdTrainer(TINY) as t:
        t.run_iteration()
        yield t


def herd_rows(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if re.search(r"\| adversary \d", ln)]


def test_ranking_sorts_the_herd_and_marks_worst_k() -> None:
    text = ranking_markdown({"iteration": 7, "adversary_returns": [5.0, -1.0, 3.0], "worst_k": [1]})
    rows = herd_rows(text)
    assert [r.split("|")[2].strip() for r in rows] == ["adversary 1", "adversary 2", "adversary 0"]
    assert "★" in rows[0] and "★" not in rows[1] and "iteration 7" in text


def test_ranking_puts_missing_values_last() -> None:
    text = ranking_markdown({"adversary_returns": [None, 2.0], "worst_k": []})
    rows = herd_rows(text)
    assert "adversary 1" in rows[0] and "nan" in rows[1]


HERD_METRICS: dict[str, Any] = {
    "iteration": 12,
    "adversary_returns": [310.0, 305.0, 900.0, 312.0],
    "worst_k": [1],
    "herd": {
        "spread": 0.4567,
        "near_min": 3,
        "near_min_epsilon": 0.05,
        "rank_correlation": -0.25,
        "same_worst_k": False,
        "worst_k_overlap": 0.0,
    },
    "adversary": {"preset": "rarl-paper", "bodies": ["foot"], "force_bound": 5.0},
    "agent_batch": "fresh",
}


def diagnostic_rows(text: str) -> dict[str, str]:
    cells = [[c.strip() for c in ln.split("|")[1:-1]] for ln in text.splitlines() if "|" in ln]
    return {c[0]: c[1] for c in cells if len(c) == 2}


def test_diagnostics_panel_shows_one_iterations_herd_diagnostics() -> None:
    text = diagnostics_markdown(HERD_METRICS)
    rows = diagnostic_rows(text)
    assert "iteration 12" in text
    assert rows["spread (coefficient of variation of R-hat)"] == "0.457"
    assert rows["near_min (within 5 % of the min)"] == "3 of 4"
    assert rows["rank correlation (adversary vs agent phase)"] == "-0.250"
    assert rows["same worst-k in both phases"] == "no (overlap 0.00)"
    assert "adversary: rarl-paper (foot, 5 N per axis)" in text and "agent batch: fresh" in text
    # no row the browser tests could take for a herd member's ("rank adversary i return")
    assert not herd_rows(text)


def test_diagnostics_panel_without_a_second_ranking_or_a_herd() -> None:
    rap = {**HERD_METRICS, "herd": {**HERD_METRICS["herd"], "rank_correlation": None}}
    rap["herd"]["same_worst_k"] = None
    rows = diagnostic_rows(diagnostics_markdown(rap))
    assert rows["rank correlation (adversary vs agent phase)"] == "- (one ranking)"
    assert rows["same worst-k in both phases"] == "- (one ranking)"
    none = diagnostics_markdown({"iteration": 2, "adversary_returns": [], "herd": {}})
    assert "no herd diagnostics this iteration" in none


def test_diagnostic_curves_track_spread_near_min_share_and_rank_correlation() -> None:
    curves = DiagnosticCurves()
    curves.add(HERD_METRICS)
    curves.add({"iteration": 13, "adversary_returns": [1.0], "herd": {}})
    data = curves.data()
    assert len(data) == len(curves.series()) == 4
    assert data[0].tolist() == [12.0, 13.0]
    assert [d[0] for d in data[1:]] == pytest.approx([0.4567, 0.75, -0.25])
    assert all(np.isnan(d[1]) for d in data[1:])


def test_curves_keep_one_column_per_series() -> None:
    curves = Curves(2)
    curves.add(
        {
            "iteration": 1,
            "undisturbed_return": 3.0,
            "worst_k_mean": 1.0,
            "adversary_returns": [1.0, 2.0],
        }
    )
    curves.add({"iteration": 2, "undisturbed_return": None, "adversary_returns": [4.0]})
    data = curves.data()
    assert len(data) == len(curves.series()) == 5
    assert data[0].tolist() == [1.0, 2.0] and np.isnan(data[1][1]) and np.isnan(data[4][1])


def test_every_hopper_geom_but_the_floor_becomes_a_mesh() -> None:
    model = build_model("Hopper-v5")
    geoms = visible_geoms(model)
    assert geoms and all(geom_mesh(model, i) is not None for i in geoms)
    floor = [i for i in range(model.ngeom) if i not in geoms]
    assert all(
        mujoco.mjtGeom(int(model.geom_type[i])) == mujoco.mjtGeom.mjGEOM_PLANE for i in floor
    )
    capsule = geom_mesh(model, geoms[0])
    assert capsule is not None and capsule.is_watertight


def test_rollout_records_poses_and_the_worst_adversarys_force(trainer: HerdTrainer) -> None:
    snapshot = Snapshot.of(trainer, [3.0, -2.0, 1.0])
    assert snapshot.adversary_index == 1
    rollout = play(snapshot, steps=20, seed=0)
    assert 2 <= len(rollout) <= 21 and rollout.adversary_index == 1
    assert rollout.geom_pos[0].shape == (build_model("Hopper-v5").ngeom, 3)
    assert np.allclose(np.linalg.norm(rollout.geom_quat[-1], axis=1), 1.0)
    forces = np.stack(rollout.force[1:])
    assert np.abs(forces).max() > 0 and np.abs(forces).max() <= snapshot.max_force


def test_offscreen_frames_render_headless(tmp_path: Path) -> None:
    assert use_headless_gl() in ("egl", "osmesa")
    model = build_model("Hopper-v5")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with FrameRenderer(model, 64) as renderer:
        frame = renderer.render(data)
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 1
    video = write_mp4(tmp_path / "v.mp4", [frame] * 5, fps=10)
    assert video.stat().st_size > 100


@pytest.mark.promise(12)
def test_live_view_binds_localhost_streams_a_rollout_and_saves_artifacts(
    trainer: HerdTrainer, tmp_path: Path
) -> None:
    options = LiveOptions(render_every=1, steps=10, fps=200.0)
    with LiveView("Hopper-v5", trainer.m, "job 1", options) as view:
        with socket.create_connection(("127.0.0.1", view.port), timeout=5):
            pass
        metrics = {"iteration": 1, "adversary_returns": [1.0, 0.5, 2.0], "worst_k": [1]}
        view.on_iteration(metrics, trainer)
        files = view.finish(tmp_path, trainer)
        assert view.rollouts == 1 and view.last_frames
        assert "adversary 1" in view.ranking.content and view.curves.rows
        view.submit(HERD_METRICS)
        deadline = time.monotonic() + 10
        while "iteration 12" not in view.diagnostics.content and time.monotonic() < deadline:
            time.sleep(0.05)
        assert view.diagnostics.content == diagnostics_markdown(HERD_METRICS)
        assert view.diagnostic_plot.data[1].tolist()[-1] == pytest.approx(0.4567)
    assert [f.name for f in files] == ["rollout.mp4", "rollout.viser"]
    assert all(f.stat().st_size > 100 for f in files)
