"""Couplings: permutations, the OT/COT limits, adaptive gamma, numerics."""

import numpy as np
import pytest

from agents.flow.conditions import ConditionDiscretizer
from agents.flow.coupling import (
    ConditionalOTCoupling,
    IndependentCoupling,
    OTCoupling,
    adaptive_gamma,
    make_coupling,
)


def batch(b=64, dim=6, n_labels=4, seed=0):
    rng = np.random.default_rng(seed)
    x0 = rng.standard_normal((b, dim))
    x1 = rng.standard_normal((b, dim)) + 2.0
    labels = rng.integers(n_labels, size=b)
    cond = np.eye(n_labels)[labels]
    return x0, x1, cond


def total_cost(x0, x1, index):
    return ((x0[index] - x1) ** 2).sum()


@pytest.mark.parametrize("name", ["independent", "ot", "cot"])
def test_every_coupling_is_a_permutation(name):
    x0, x1, cond = batch()
    index = make_coupling(name).pair(x0, x1, cond, np.random.default_rng(1))
    assert sorted(index) == list(range(len(x0)))
    paired = make_coupling(name).couple(x0, x1, cond, np.random.default_rng(1))
    assert np.array_equal(paired, x0[index])


def test_ot_is_the_exact_minimum_cost_pairing():
    x0, x1, _ = batch(b=7)
    index = OTCoupling().pair(x0, x1)
    from itertools import permutations

    best = min(total_cost(x0, x1, np.array(p)) for p in permutations(range(7)))
    assert total_cost(x0, x1, index) == pytest.approx(best)
    assert total_cost(x0, x1, index) < total_cost(x0, x1, IndependentCoupling().pair(x0, x1))


def test_pot_backend_gives_the_same_pairing_as_scipy():
    x0, x1, cond = batch(b=128)
    assert np.array_equal(OTCoupling("scipy").pair(x0, x1), OTCoupling("pot").pair(x0, x1))
    cot_s = ConditionalOTCoupling(backend="scipy").pair(x0, x1, cond, np.random.default_rng(3))
    cot_p = ConditionalOTCoupling(backend="pot").pair(x0, x1, cond, np.random.default_rng(3))
    assert np.array_equal(cot_s, cot_p)


def test_one_cluster_makes_cot_equal_ot():
    x0, x1, _ = batch()
    features = np.random.default_rng(5).standard_normal((len(x0), 3))
    cond = ConditionDiscretizer(n_clusters=1).fit_predict(features)
    cot = ConditionalOTCoupling("adaptive").pair(x0, x1, cond, np.random.default_rng(0))
    assert np.array_equal(cot, OTCoupling().pair(x0, x1))


def test_gamma_zero_is_ot():
    x0, x1, cond = batch()
    cot = ConditionalOTCoupling(0.0).pair(x0, x1, cond, np.random.default_rng(0))
    assert np.array_equal(cot, OTCoupling().pair(x0, x1))


@pytest.mark.parametrize("gamma", [1e3, 1e9, float("inf")])
def test_large_gamma_pairs_only_equal_conditions(gamma):
    x0, x1, cond = batch(b=96)
    index, cond0 = ConditionalOTCoupling(gamma).pair_with_conditions(
        x0, x1, cond, np.random.default_rng(2)
    )
    assert np.array_equal(cond0[index], cond)
    # Within the constraint it is still OT: no cheaper pairing of equal conditions exists
    # for any two targets swapping their noise.
    for j, k in [(0, 1), (2, 5), (10, 40)]:
        if np.array_equal(cond[j], cond[k]):
            swapped = index.copy()
            swapped[[j, k]] = swapped[[k, j]]
            assert total_cost(x0, x1, index) <= total_cost(x0, x1, swapped) + 1e-9


def test_huge_finite_gamma_matches_the_infinite_limit():
    x0, x1, cond = batch(b=64)
    finite = ConditionalOTCoupling(1e12).pair(x0, x1, cond, np.random.default_rng(4))
    limit = ConditionalOTCoupling(float("inf")).pair(x0, x1, cond, np.random.default_rng(4))
    assert np.array_equal(finite, limit)


def test_unique_conditions_make_cot_independent():
    """K = |D|: each target has its own condition, so noise i goes to the target whose
    condition it drew, a uniformly random pairing (I-CFM)."""
    x0, x1, _ = batch(b=50)
    cond = np.arange(50, dtype=float)[:, None]
    index, cond0 = ConditionalOTCoupling(float("inf")).pair_with_conditions(
        x0, x1, cond, np.random.default_rng(8)
    )
    assert np.array_equal(cond0[index], cond)
    perm = np.random.default_rng(8).permutation(50)
    assert np.array_equal(perm[index], np.arange(50))


def test_adaptive_gamma_formula():
    rng = np.random.default_rng(0)
    x0, x1 = rng.standard_normal((5, 3)), rng.standard_normal((5, 3))
    c0, c1 = rng.standard_normal((5, 2)), rng.standard_normal((5, 2))
    spatial = ((x0[:, None] - x1[None]) ** 2).sum(-1)
    condition = ((c0[:, None] - c1[None]) ** 2).sum(-1)
    expected = 10 * np.mean(np.sqrt(spatial)) / np.mean(np.sqrt(condition))
    assert adaptive_gamma(spatial, condition) == pytest.approx(expected)
    assert adaptive_gamma(spatial, np.zeros_like(condition)) == 0.0


def test_adaptive_gamma_keeps_conditions_mostly_matched():
    x0, x1, cond = batch(b=256, n_labels=8)
    index, cond0 = ConditionalOTCoupling("adaptive").pair_with_conditions(
        x0, x1, cond, np.random.default_rng(0)
    )
    matched = (cond0[index] == cond).all(1).mean()
    assert matched > 0.95


def test_cot_is_reproducible_for_a_seed_and_varies_across_seeds():
    x0, x1, cond = batch()
    cot = ConditionalOTCoupling()
    a = cot.pair(x0, x1, cond, np.random.default_rng(1))
    b = cot.pair(x0, x1, cond, np.random.default_rng(1))
    c = cot.pair(x0, x1, cond, np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_chunks_are_flattened_for_the_cost():
    rng = np.random.default_rng(0)
    x0, x1 = rng.standard_normal((32, 4, 2)), rng.standard_normal((32, 4, 2))
    index = OTCoupling().pair(x0, x1)
    assert np.array_equal(index, OTCoupling().pair(x0.reshape(32, -1), x1.reshape(32, -1)))


def test_bad_inputs_raise_clear_errors():
    x0, x1, cond = batch()
    with pytest.raises(ValueError, match="same shape"):
        OTCoupling().pair(x0, x1[:-1])
    with pytest.raises(ValueError, match="needs the targets' conditions"):
        ConditionalOTCoupling().pair(x0, x1, None)
    with pytest.raises(ValueError, match="rows for a batch"):
        ConditionalOTCoupling().pair(x0, x1, cond[:-1])
    with pytest.raises(ValueError, match="gamma must be"):
        ConditionalOTCoupling(-1.0)
    with pytest.raises(ValueError, match="unknown coupling 'sinkhorn'"):
        make_coupling("sinkhorn")
