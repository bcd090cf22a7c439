"""Training rows drawn cluster by cluster, so that COT's coupling has pairs to match.

COT pairs a target only with noise drawn for its own condition (a K-means cluster). With K
clusters and a batch of B rows drawn uniformly, a row shares its cluster with about
``(B - 1) sum_k p_k^2`` others (about 1 at K = 64, B = 64): the assignment has almost nothing
to choose from and the pairs are close to independent ones. `ClusterDraw` draws a batch as
``B / m`` groups of ``m`` rows, each group from one cluster, so every cluster in the batch
has at least ``m`` rows to pair among.

What a row is trained on does not change: a group's cluster is drawn with probability
``n_k / N`` and its rows uniformly within the cluster, so every row of a batch is each
sample with probability ``1 / N``, as with a uniform draw. Only which rows share a batch
changes.
"""

from __future__ import annotations

import numpy as np


class ClusterDraw:
    """Draws training rows ``m`` at a time from one cluster.

    Args:
        labels: ``(N,)`` cluster of each sample (any hashable integers).
        rows_per_cluster: m, the rows of each group.

    Raises:
        ValueError: On an empty or non-1-D ``labels`` or ``rows_per_cluster < 1``.
    """

    def __init__(self, labels: np.ndarray, rows_per_cluster: int) -> None:
        labels = np.asarray(labels)
        if labels.ndim != 1 or len(labels) == 0:
            raise ValueError(f"labels must be (N,) with N >= 1, got shape {labels.shape}")
        if rows_per_cluster < 1:
            raise ValueError(f"rows_per_cluster must be >= 1, got {rows_per_cluster}")
        self.rows_per_cluster = rows_per_cluster
        _, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
        order = np.argsort(inverse, kind="stable")
        #: The samples of each cluster, by cluster.
        self.members = np.split(order, np.cumsum(counts)[:-1])
        self.weights = counts / counts.sum()

    @classmethod
    def from_conditions(cls, conditions: np.ndarray, rows_per_cluster: int) -> ClusterDraw:
        """From ``(N, C)`` condition vectors (equal rows are one cluster), as COT's
        discretiser gives them."""
        conditions = np.asarray(conditions)
        if conditions.ndim != 2:
            raise ValueError(f"conditions must be (N, C), got shape {conditions.shape}")
        _, labels = np.unique(conditions, axis=0, return_inverse=True)
        return cls(labels.reshape(-1), rows_per_cluster)

    def __call__(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` sample indices (a multiple of m): ``size / m`` consecutive groups of m,
        each from one cluster. A cluster drawn for several groups gives them distinct rows
        while it has enough; a cluster smaller than its groups repeats rows."""
        m = self.rows_per_cluster
        if size % m:
            raise ValueError(f"size must be a multiple of rows_per_cluster {m}, got {size}")
        slots = rng.choice(len(self.members), size // m, p=self.weights)
        rows = np.empty((size // m, m), dtype=np.int64)
        for k in np.unique(slots):
            groups = np.flatnonzero(slots == k)
            members = self.members[k]
            need = len(groups) * m
            rows[groups] = rng.choice(members, need, replace=len(members) < need).reshape(-1, m)
        return rows.reshape(-1)
