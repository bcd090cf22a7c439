"""The quickstart's moons stage: its metric and its data are what it says."""

from __future__ import annotations

import numpy as np
import pytest

from cot_gym.moons import METHODS, moons_table, run_moons, sample_moons, w2_squared


def test_w2_squared_is_zero_on_equal_sets_and_the_squared_shift_of_a_translate():
    points = np.random.default_rng(0).normal(size=(200, 2))
    assert w2_squared(points, points) == pytest.approx(0.0, abs=1e-12)
    assert w2_squared(points, points + np.array([3.0, 4.0])) == pytest.approx(25.0)


def test_sample_moons_keeps_the_asked_for_moon():
    rng = np.random.default_rng(0)
    labels, points = sample_moons(500, rng, label=0)
    assert labels.shape == (500, 1) and points.shape == (500, 2) and not labels.any()
    assert points[:, 1].mean() > 0.3  # make_moons' label 0 is the upper moon
    labels, _ = sample_moons(1000, rng)
    assert 0.4 < labels.mean() < 0.6


def test_run_moons_scores_every_method_at_every_sampler():
    scores = run_moons(steps=3, n_train=512, n_eval=50)
    assert list(scores) == list(METHODS)
    for by_sampler in scores.values():
        assert set(by_sampler) == {"euler-1", "midpoint-2"}
        assert all(np.isfinite(v) and v >= 0 for v in by_sampler.values())
    assert moons_table(scores).splitlines()[2].startswith("CFM")
