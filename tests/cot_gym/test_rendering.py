"""Offscreen rendering finds a backend that works, or says what to install (never half-fails)."""

import subprocess
import sys
import textwrap

import pytest

from cot_gym.suites import rendering
from cot_gym.suites.rendering import INSTALL_HINT, RenderingUnavailableError, choose_backend
from cot_gym.tasks import make_env


def probes(*working: str) -> dict:
    return {name: (lambda name=name: name in working) for name in rendering.HEADLESS_BACKENDS}


@pytest.mark.parametrize(
    ("working", "chosen"),
    [(("egl",), "egl"), (("osmesa",), "osmesa"), (("egl", "osmesa"), "egl")],
)
def test_unset_mujoco_gl_takes_the_first_headless_backend_that_works(working, chosen):
    assert choose_backend(None, probes(*working)) == chosen
    assert choose_backend("  ", probes(*working)) == chosen


def test_no_backend_is_one_error_naming_the_packages():
    with pytest.raises(RenderingUnavailableError, match="neither EGL nor OSMesa") as error:
        choose_backend(None, probes())
    assert INSTALL_HINT in str(error.value)
    assert "libegl1" in str(error.value) and "libosmesa6" in str(error.value)


def test_the_users_setting_is_kept_and_checked():
    assert choose_backend("glfw", probes()) == "glfw"  # not headless: the user knows their display
    assert choose_backend("OSMesa", probes("osmesa")) == "osmesa"
    with pytest.raises(RenderingUnavailableError, match=r"MUJOCO_GL='osmesa'.*libosmesa6"):
        choose_backend("osmesa", probes("egl"))


@pytest.fixture
def no_backend(monkeypatch):
    """A machine where neither EGL nor OSMesa works, as the probe sees it."""
    monkeypatch.setattr(rendering, "PROBES", probes())
    monkeypatch.setattr(rendering, "_selected", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)


@pytest.mark.parametrize("name", ["fetch-reach", "pointmaze-medium", "mw-push"])
def test_without_a_backend_pixel_modes_fail_clearly_and_state_modes_work(no_backend, name):
    with pytest.raises(RenderingUnavailableError, match="apt-get install libosmesa6"):
        make_env(name, obs_mode="pixels")
    env = make_env(name)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_rendering_tests_skip_with_that_message_when_no_backend(no_backend, request):
    with pytest.raises(pytest.skip.Exception, match=r"neither EGL nor OSMesa.*libosmesa6"):
        request.getfixturevalue("mujoco_rendering")


FAILING_RENDER_TEST = textwrap.dedent(
    """
    import gymnasium as gym
    import numpy as np
    from gymnasium import spaces

    from cot_gym.suites.observations import RenderObservation


    class HalfBuiltContext:
        # What mujoco.osmesa.GLContext is when its library is missing: the constructor raises
        # before the handle is set, and the finalizer then fails on the missing attribute.
        def __init__(self):
            self.cycle = [self] + [object() for _ in range(1000)]
            raise RuntimeError("OSMesaCreateContextExt: the library was not found")

        def __del__(self):
            self.handle.free()


    class BrokenGLEnv(gym.Env):
        observation_space = spaces.Box(-1, 1, (3,), np.float32)
        action_space = spaces.Box(-1, 1, (2,), np.float32)
        render_mode = "rgb_array"

        def reset(self, *, seed=None, options=None):
            return np.zeros(3, np.float32), {}

        def render(self):
            viewer = HalfBuiltContext()
            return viewer


    # Several failures: the garbage of one is collected while a later one is being reported.
    def test_pixels_from_a_broken_opengl():
        RenderObservation(BrokenGLEnv(), 8, 8, "pixels").reset(seed=0)


    def test_pixels_from_a_broken_opengl_again():
        RenderObservation(BrokenGLEnv(), 8, 8, "pixels").reset(seed=1)


    def test_and_once_more():
        RenderObservation(BrokenGLEnv(), 8, 8, "pixels").reset(seed=2)
    """
)


def test_a_failed_render_leaves_pytest_its_summary_and_exit_code(tmp_path):
    """Reporting a failure must not meet a half-built context's finalizer in mid-parse.

    Without :func:`cot_gym.suites.rendering.render_frame`'s clean-up this file reproduces
    CPython 3.11's ``SystemError: AST constructor recursion depth mismatch``: the previous
    failure's context is collected during pytest's ``ast.parse``, and its finalizer's traceback,
    formatted by pytest's unraisable-exception hook, parses again inside that parse.
    """
    (tmp_path / "test_broken_gl.py").write_text(FAILING_RENDER_TEST)
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert "INTERNALERROR" not in done.stdout + done.stderr, done.stdout[-3000:]
    assert done.returncode == 1, done.stdout[-3000:]
    assert done.stdout.strip().splitlines()[-1].startswith("3 failed"), done.stdout[-3000:]
    assert "RenderingUnavailableError" in done.stdout
