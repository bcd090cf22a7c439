"""Adapters that turn third-party simulators (gymnasium-robotics, Meta-World) into cot-gym tasks.

Each module exposes one ``make_*_env`` factory, importable as a string entry point, so the
registered ids stay serialisable (Minari stores ``env.spec`` as JSON).
"""

import os

# Headless offscreen rendering by default. Left unset, Gymnasium probes glfw, then EGL, then
# OSMesa, and on a machine without a display or GPU the first probes leave OpenGL half set
# up so that the OSMesa fallback fails too. Set MUJOCO_GL=egl to render on a GPU.
os.environ.setdefault("MUJOCO_GL", "osmesa")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
