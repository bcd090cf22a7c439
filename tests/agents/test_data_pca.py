"""Image PCA of the COT conditions: centred with the fitted mean, memory-bounded fit."""

from __future__ import annotations

import numpy as np

from agents.flow.conditions import ImagePCA


def structured_frames(n: int, dim: int = 300, rank: int = 5, seed: int = 0) -> np.ndarray:
    """Low-rank frames with a large common offset (as images have: a mean background)."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(rank, dim))
    frames = rng.normal(size=(n, rank)) @ basis + 3.0 + 0.01 * rng.normal(size=(n, dim))
    return frames.astype(np.float32)


def test_one_sample_gets_the_same_features_alone_as_in_a_batch() -> None:
    frames = structured_frames(400)
    pca = ImagePCA(n_components=5, seed=0).fit(len(frames), lambda rows: frames[rows])
    batch = pca.transform(frames[:64])
    for i in (0, 17, 63):
        np.testing.assert_allclose(pca.transform(frames[i : i + 1])[0], batch[i], atol=1e-4)
    # Centring with a batch's own mean would send a lone sample to 0; the fitted mean does not.
    assert np.abs(pca.transform(frames[:1])).max() > 0.1
    np.testing.assert_allclose(pca.mean_, frames.mean(0), atol=1e-4)
    np.testing.assert_allclose(
        batch, (frames[:64] - frames.mean(0)) @ pca.components_.T, rtol=1e-4, atol=1e-3
    )


def test_features_capture_the_frames_variance() -> None:
    frames = structured_frames(400)
    pca = ImagePCA(n_components=5, seed=0).fit(len(frames), lambda rows: frames[rows])
    centred = frames - pca.mean_
    reconstructed = pca.transform(frames) @ pca.components_
    residual = ((centred - reconstructed) ** 2).sum() / (centred**2).sum()
    assert residual < 1e-3


def test_fit_loads_at_most_max_fit_frames() -> None:
    frames = structured_frames(1000)
    requested: list[int] = []

    def load(rows: np.ndarray) -> np.ndarray:
        requested.append(len(rows))
        assert (np.diff(rows) > 0).all()  # sorted, distinct: a cheap gather from storage
        return frames[rows]

    pca = ImagePCA(n_components=5, max_fit_frames=200, seed=0).fit(len(frames), load)
    assert requested == [200]
    # A subsample of a low-rank set spans the same subspace: features of unseen frames hold.
    centred = frames - pca.mean_
    residual = ((centred - pca.transform(frames) @ pca.components_) ** 2).sum()
    assert residual / (centred**2).sum() < 1e-3
