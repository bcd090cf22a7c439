"""Fixtures shared by every test folder, and the thread budget of parallel test workers."""

import os

import pytest

from cot_gym.suites.rendering import RenderingUnavailableError, offscreen_backend


@pytest.fixture
def mujoco_rendering() -> str:
    """The OpenGL backend MuJoCo renders with here; skips, saying what to install, if none works."""
    try:
        return offscreen_backend()
    except RenderingUnavailableError as error:
        pytest.skip(str(error))


def pytest_configure(config: pytest.Config) -> None:
    # Each pytest-xdist worker gets its share of the cores: workers with torch's default of one
    # thread per core would oversubscribe them (and the processes the tests start inherit it).
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers is not None:
        import torch

        threads = max(1, (os.cpu_count() or 1) // int(workers))
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)
