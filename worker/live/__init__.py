"""The live view of a training job: a viser server per job, off-screen MuJoCo rendering.

Imported by the worker before MuJoCo is: MUJOCO_GL defaults to EGL here
(render.py falls back to OSMesa). The RL core never imports this package.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasterizer (llvmpipe) starts one thread per core: one is plenty for
# 240 x 240 frames and leaves the other cores to training.
os.environ.setdefault("LP_NUM_THREADS", "1")
