"""Pair diagnostics of a coupling on real demos, shared by `pusht_recipe.py couplings` and
`pusht_pixels.py conditions`: how far apart the (noise, chunk) pairs it builds are, how
often COT pairs across clusters and how many rows of a batch share a cluster."""

from __future__ import annotations

from typing import Any

import numpy as np


def record_crossing_pairs(coupling: Any) -> list[float]:
    """Per batch from now on, the share of COT's pairs whose noise row was drawn with another
    cluster's condition than its target's (the adaptive gamma makes the condition term a
    soft cost); an empty list for the other couplings."""
    shares: list[float] = []
    if not hasattr(coupling, "pair_with_conditions"):
        return shares
    pair_with_conditions = coupling.pair_with_conditions

    def recording(x0, x1, cond, rng=None):
        index, cond0 = pair_with_conditions(x0, x1, cond, rng)
        target = np.asarray(cond, dtype=np.float64).reshape(len(cond), -1)
        shares.append(float(np.mean(np.any(cond0[index] != target, axis=1))))
        return index, cond0

    coupling.pair_with_conditions = recording
    return shares


def record_cluster_rows(coupling: Any) -> list[float]:
    """Per batch from now on, the mean over its rows of how many of the batch's rows share
    the row's cluster (itself included): what COT's assignment has to choose from. Empty for
    the other couplings."""
    counts: list[float] = []
    if not hasattr(coupling, "pair_with_conditions"):
        return counts
    pair_with_conditions = coupling.pair_with_conditions

    def recording(x0, x1, cond, rng=None):
        _, labels, sizes = np.unique(
            np.asarray(cond).reshape(len(cond), -1), axis=0, return_inverse=True,
            return_counts=True,
        )  # fmt: skip
        counts.append(float(sizes[labels.reshape(-1)].mean()))
        return pair_with_conditions(x0, x1, cond, rng)

    coupling.pair_with_conditions = recording
    return counts


def mean_pair_cost(builder: Any, batches: int, seed: int) -> float:
    """Mean ``||x0 - x1||^2`` over ``batches`` training batches of ``builder`` (seeded
    ``[seed, b]``): how far apart the (noise, chunk) pairs its coupling builds are."""
    costs = []
    for b in range(batches):
        batch = builder(np.random.default_rng([seed, b]))
        x1 = batch["actions"].reshape(len(batch["actions"]), -1)
        x0 = batch["noise"].reshape(len(batch["noise"]), -1)
        costs.append(float(((x0 - x1) ** 2).sum(1).mean()))
    return float(np.mean(costs))
