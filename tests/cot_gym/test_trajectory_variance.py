"""Trajectory variance separates multimodal from unimodal sets of trajectories."""

import numpy as np
import pytest

from cot_gym.trajectory_variance import normalize_actions, trajectory_variance


def _routes(signs, rng, length=40, noise=0.02):
    """2-D paths from (0, 0) to (1, 0) bulging up (+1) or down (-1) around an obstacle."""
    t = np.linspace(0.0, 1.0, length)[:, None]
    return [
        np.hstack([t, sign * 0.5 * np.sin(np.pi * t)]) + noise * rng.normal(size=(length, 2))
        for sign in signs
    ]


def test_bimodal_set_has_much_larger_variance_than_unimodal():
    rng = np.random.default_rng(0)
    unimodal = trajectory_variance(_routes([1] * 12, rng))
    bimodal = trajectory_variance(_routes([1, -1] * 6, rng))
    assert bimodal > 10 * unimodal


def test_identical_trajectories_have_zero_variance():
    path = _routes([1], np.random.default_rng(1))[0]
    assert trajectory_variance([path, path.copy(), path.copy()]) == pytest.approx(0.0, abs=1e-12)


def test_time_warping_is_not_counted_as_spread():
    # The same path run at different speeds (and lengths) is one mode for DTW.
    rng = np.random.default_rng(2)
    clocks = [np.linspace(0, 1, n)[:, None] ** p for n, p in ((30, 1.0), (45, 1.5), (60, 0.7))]
    warped = [np.hstack([t, 0.5 * np.sin(np.pi * t)]) for t in clocks]
    spread = trajectory_variance(_routes([1, -1, 1], rng))
    assert trajectory_variance(warped) < 0.1 * spread


def test_rejects_fewer_than_two_mixed_dimensions_or_non_finite_actions():
    with pytest.raises(ValueError, match="at least 2"):
        trajectory_variance([np.zeros((5, 2))])
    with pytest.raises(ValueError, match="one d"):
        trajectory_variance([np.zeros((5, 2)), np.zeros((5, 3))])
    with pytest.raises(ValueError, match="one d"):
        trajectory_variance([np.zeros((5, 2)), np.zeros((0, 2))])
    broken = np.zeros((5, 2))
    broken[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"trajectories \[1\] hold NaN"):
        trajectory_variance([np.zeros((5, 2)), broken, np.zeros((4, 2))])


def test_normalize_actions_maps_bounds_to_unit_interval():
    low, high = np.array([0.0, -2.0, -np.inf]), np.array([512.0, 2.0, np.inf])
    actions = np.array([[0.0, -2.0, 7.0], [512.0, 2.0, -3.0], [256.0, 0.0, 0.0]])
    out = normalize_actions(actions, low, high)
    np.testing.assert_allclose(out, [[-1, -1, 7], [1, 1, -3], [0, 0, 0]])


_MEASURE_IN_A_FRESH_PROCESS = """
import json, sys
import numpy as np
from numba.core.dispatcher import Dispatcher
from cot_gym.trajectory_variance import trajectory_variance
rng = np.random.default_rng(0)
tv = trajectory_variance([rng.normal(size=(30, 2)), rng.normal(size=(25, 2))], max_iter=3)
kernels = [v for n, m in list(sys.modules.items()) if n.startswith("tslearn.")
           for v in vars(m).values() if isinstance(v, Dispatcher) and v.signatures]
print(json.dumps({"tv": tv, "misses": sum(sum(k.stats.cache_misses.values()) for k in kernels),
                  "hits": sum(sum(k.stats.cache_hits.values()) for k in kernels)}))
"""


def test_a_second_process_loads_every_dtw_kernel_from_the_disk_cache(tmp_path):
    """tslearn's kernels are closures over other kernels: keyed on numba's pickle of what
    they capture, each process missed the cache, recompiled and added files to it."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}

    def measure() -> dict:
        out = subprocess.run([sys.executable, "-c", _MEASURE_IN_A_FRESH_PROCESS], env=env,
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
        return json.loads(out.splitlines()[-1])

    cold = measure()
    files = sorted(p.name for p in tmp_path.rglob("*.nbc"))
    warm = measure()
    assert cold["misses"] > 0 and files
    assert warm["misses"] == 0 and warm["hits"] > 0
    assert sorted(p.name for p in tmp_path.rglob("*.nbc")) == files
    assert warm["tv"] == cold["tv"]
