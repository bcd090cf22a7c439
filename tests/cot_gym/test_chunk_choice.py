"""Choosing among candidate chunks: ``best_of_n`` keeps the most coherent one; ``bid``
(Bidirectional Decoding) keeps, among the coherent half, the one in the policy's main mode
and away from a weak policy's samples."""

import numpy as np
import pytest

from cot_gym.wrappers.chunk_choice import backward_costs, bidirectional_choice, closest_to_target

H, A = 4, 2


def chunks(*levels: float) -> np.ndarray:
    """Constant chunks ``(len(levels), H, A)``, one per level."""
    return np.stack([np.full((H, A), level, np.float32) for level in levels])


def test_backward_cost_weighs_each_row_of_the_squared_distance():
    target, weights = np.zeros((H, A)), np.array([1.0, 0.5, 0.0, 0.0])
    costs = backward_costs(chunks(1.0, 2.0), target, weights)
    np.testing.assert_allclose(costs, [1.5 * A * 1.0, 1.5 * A * 4.0])


def test_best_of_n_keeps_the_candidate_nearest_the_executing_rows():
    target, weights = np.full((H, A), 2.0), np.ones(H)
    assert closest_to_target(chunks(0.0, 2.1, 5.0), target, weights) == 1
    assert closest_to_target(chunks(0.0, 2.1), None, None) == 0  # a first chunk: no target


def test_bid_keeps_only_the_coherent_half_even_against_a_tighter_mode():
    # Two candidates agree with what runs; two others agree closely with each other only.
    target, weights = np.zeros((H, A)), np.ones(H)
    assert bidirectional_choice(chunks(0.0, 0.3, 3.0, 3.01), target, weights) in (0, 1)


def test_bid_forward_contrast_prefers_the_main_mode_without_a_target():
    # Three samples near 1, one outlier at 4: the outlier is never kept.
    assert bidirectional_choice(chunks(4.0, 1.0, 1.1, 0.9), None, None) in (1, 2, 3)


def test_bid_moves_away_from_the_weak_policys_samples():
    candidates = chunks(1.0, 1.1, 2.0, 2.1)  # two modes, equally tight
    near_low, near_high = chunks(1.0, 1.05, 1.1), chunks(2.0, 2.05, 2.1)
    assert bidirectional_choice(candidates, None, None, negatives=near_low) in (2, 3)
    assert bidirectional_choice(candidates, None, None, negatives=near_high) in (0, 1)


def test_bid_with_one_candidate_returns_it():
    assert bidirectional_choice(chunks(3.0), np.zeros((H, A)), np.ones(H)) == 0


def test_bid_refuses_weak_chunks_of_another_shape():
    weak = np.zeros((3, H, A + 1), np.float32)
    with pytest.raises(ValueError, match=r"got \(4, 3\), the policy's \(4, 2\)"):
        bidirectional_choice(chunks(1.0, 2.0), None, None, negatives=weak)
