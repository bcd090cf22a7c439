"""Fixtures shared by every test folder."""

import pytest

from cot_gym.suites.rendering import RenderingUnavailableError, offscreen_backend


@pytest.fixture
def mujoco_rendering() -> str:
    """The OpenGL backend MuJoCo renders with here; skips, saying what to install, if none works."""
    try:
        return offscreen_backend()
    except RenderingUnavailableError as error:
        pytest.skip(str(error))
