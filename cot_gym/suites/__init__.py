"""Adapters that turn third-party simulators (gymnasium-robotics, Meta-World) into cot-gym tasks.

Each module exposes one ``make_*_env`` factory, importable as a string entry point, so the
registered ids stay serialisable (Minari stores ``env.spec`` as JSON). Offscreen rendering picks
its OpenGL backend when a factory first makes an env that renders (:mod:`.rendering`).
"""
