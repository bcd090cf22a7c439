"""Min-max normalisation to [-1, 1] and image normalisation: what training and predict share."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.common.normalize import MIN_RANGE, MinMaxNormalizer, normalize_image


def test_round_trip_maps_each_dimension_range_to_minus_one_one() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4)) * [1.0, 100.0, 1e-3, 5.0] + [0.0, -50.0, 3.0, 1.0]
    x = x.astype(np.float32)  # what datasets hold; fit and normalise in float32 round-trip
    norm = MinMaxNormalizer.fit(x)
    y = norm.normalize(x)
    np.testing.assert_allclose(y.min(0), -1.0, atol=1e-5)
    np.testing.assert_allclose(y.max(0), 1.0, atol=1e-5)
    np.testing.assert_allclose(norm.unnormalize(y), x, rtol=1e-5, atol=1e-5 * np.abs(x).max())
    torch_back = norm.unnormalize_torch(torch.as_tensor(y)).numpy()
    np.testing.assert_allclose(torch_back, norm.unnormalize(y), rtol=1e-6, atol=1e-6)


def test_constant_dimensions_are_centred_not_blown_up() -> None:
    rng = np.random.default_rng(1)
    x = np.stack(
        [rng.uniform(-2, 2, 100), np.full(100, 7.5), 3.0 + rng.uniform(0, MIN_RANGE / 10, 100)],
        axis=1,
    ).astype(np.float32)
    norm = MinMaxNormalizer.fit(x)
    y = norm.normalize(x)
    assert np.isfinite(y).all()
    np.testing.assert_allclose(y[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], x[:, 2] - x[:, 2].mean(), atol=1e-6)  # scale 1
    np.testing.assert_allclose(norm.unnormalize(y), x, atol=1e-6)
    # A test value off the constant keeps its offset (nothing is lost, no division by ~0).
    probe = np.array([[0.0, 8.5, 3.0]], np.float32)
    np.testing.assert_allclose(norm.normalize(probe)[0, 1], 1.0, atol=1e-6)


def test_per_element_statistics_for_multi_dimensional_features() -> None:
    x = np.arange(24, dtype=np.float32).reshape(4, 3, 2)
    norm = MinMaxNormalizer.fit(x)
    assert norm.shape == (3, 2)
    y = norm.normalize(x)
    np.testing.assert_allclose(y[0], -1.0)
    np.testing.assert_allclose(y[-1], 1.0)


def test_state_dict_round_trip_is_exact() -> None:
    x = np.random.default_rng(2).normal(size=(50, 3)).astype(np.float32)
    norm = MinMaxNormalizer.fit(x)
    restored = MinMaxNormalizer.from_state_dict(norm.state_dict())
    np.testing.assert_array_equal(restored.normalize(x), norm.normalize(x))
    np.testing.assert_array_equal(restored.unnormalize(x), norm.unnormalize(x))


def test_fit_on_empty_data_is_refused() -> None:
    with pytest.raises(ValueError, match="empty"):
        MinMaxNormalizer.fit(np.zeros((0, 3)))


def test_images_become_float_chw_in_minus_one_one() -> None:
    images = np.zeros((2, 5, 4, 3), np.uint8)
    images[0, 1, 2] = [0, 128, 255]
    out = normalize_image(images)
    assert out.shape == (2, 3, 5, 4) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, :, 1, 2], [-1.0, 128 * 2 / 255 - 1, 1.0], atol=1e-6)
    assert (out[1] == -1.0).all()
