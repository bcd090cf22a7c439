"""The COT condition discretiser."""

import numpy as np
import pytest

from agents.flow.conditions import ConditionDiscretizer


def test_discrete_conditions_keep_one_centroid_per_value():
    labels = np.random.default_rng(0).integers(3, size=500).astype(np.float32)[:, None]
    cond = ConditionDiscretizer(64).fit_predict(labels)
    np.testing.assert_array_equal(cond, labels)


def test_kmeans_conditions_are_nearest_centroids():
    rng = np.random.default_rng(0)
    features = rng.standard_normal((2000, 4)).astype(np.float32)
    disc = ConditionDiscretizer(16, seed=0)
    cond = disc.fit_predict(features)
    assert len(np.unique(cond, axis=0)) == 16
    dists = ((features[:, None] - disc.centroids_[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(cond, disc.centroids_[dists.argmin(1)])


def test_one_cluster_maps_everything_to_the_mean():
    features = np.random.default_rng(1).standard_normal((300, 2)).astype(np.float32)
    cond = ConditionDiscretizer(1).fit_predict(features)
    np.testing.assert_allclose(cond, np.broadcast_to(features.mean(0), cond.shape), atol=1e-5)


def test_none_uses_raw_features():
    features = np.random.default_rng(1).standard_normal((10, 2)).astype(np.float32)
    np.testing.assert_array_equal(ConditionDiscretizer(None).fit_predict(features), features)


def test_invalid_inputs():
    with pytest.raises(ValueError, match="n_clusters must be >= 1"):
        ConditionDiscretizer(0)
    with pytest.raises(ValueError, match=r"must be \(N, F\) with N >= 1"):
        ConditionDiscretizer(4).fit_predict(np.zeros((0, 3)))
