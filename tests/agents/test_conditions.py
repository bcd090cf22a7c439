"""The COT condition discretiser."""

import numpy as np
import pytest

from agents.flow.conditions import ConditionDiscretizer
from agents.flow.coupling import ConditionalOTCoupling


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


def test_as_many_clusters_as_windows_gives_each_window_its_own_condition():
    # K = |D|: no K-means; each distinct feature row is its own centroid (identical rows,
    # here the last, necessarily share one).
    rng = np.random.default_rng(2)
    features = rng.standard_normal((400, 20)).astype(np.float32)
    features[-1] = features[0]
    disc = ConditionDiscretizer(len(features))
    cond = disc.fit_predict(features)
    np.testing.assert_array_equal(cond, features)
    assert len(disc.centroids_) == len(features) - 1

    # COT on such conditions pairs every target with the noise that drew its own condition,
    # a random permutation of independent noise: CFM's pairing.
    rows = rng.choice(len(features) - 1, 64, replace=False)
    x0 = rng.standard_normal((64, 16))
    x1 = rng.standard_normal((64, 16))
    index, cond0 = ConditionalOTCoupling().pair_with_conditions(x0, x1, cond[rows], rng)
    np.testing.assert_array_equal(cond0[index], cond[rows])
