"""The COT condition encoder: observation window -> discrete condition (a K-means centroid).

``c = Q(E(o))``: ``E`` reduces the observation window to a feature vector (PCA of the
images, frame by frame and camera-concatenated, with the normalised low-dim parts appended
as they are) and ``Q`` replaces it by its nearest of ``K`` K-means centroids. Both are fitted
once on the training set before training; the conditions only steer the coupling, the
network always sees the full observation.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA

#: K-means runs on at most this many samples; the rest are assigned to the fitted centroids.
KMEANS_FIT_SAMPLES = 50_000


class ImagePCA:
    """PCA of flattened, normalised image frames, fitted memory-bounded on a frame subsample.

    Each frame is encoded once (windows share frames), so a window's image features are its
    frames' features concatenated. Centring always uses the *fitted* mean, so a sample gets the
    same features whatever batch it comes in.

    Args:
        n_components: number of principal components per frame (official code: 50).
        max_fit_frames: frames in the randomised-SVD fit (peak memory ~ frames x pixels x 4 B).
    """

    def __init__(self, n_components: int = 50, max_fit_frames: int = 4000, seed: int = 0):
        self.n_components = n_components
        self.max_fit_frames = max_fit_frames
        self.seed = seed
        self.mean_: np.ndarray | None = None
        self.components_: np.ndarray | None = None
        self.fit_seconds: float | None = None

    def fit(self, n_frames: int, load: Callable[[np.ndarray], np.ndarray]) -> ImagePCA:
        """Fit on a subsample of frames; ``load(rows) -> (len(rows), D)`` float32 frames
        (a fresh array: the fit centres it in place)."""
        start = time.perf_counter()
        rng = np.random.default_rng(self.seed)
        rows = np.sort(rng.choice(n_frames, min(n_frames, self.max_fit_frames), replace=False))
        frames = load(rows)
        n_components = min(self.n_components, *frames.shape)
        # copy=False: centre the freshly loaded frames in place rather than a second copy.
        pca = PCA(n_components, svd_solver="randomized", copy=False, random_state=self.seed)
        pca.fit(frames)
        self.mean_ = pca.mean_.astype(np.float32)
        self.components_ = pca.components_.astype(np.float32)
        self.fit_seconds = time.perf_counter() - start
        return self

    def transform(self, frames: np.ndarray) -> np.ndarray:
        """``(N, D)`` float frames -> ``(N, n_components)`` features."""
        if self.mean_ is None or self.components_ is None:
            raise RuntimeError("ImagePCA.transform called before fit")
        if frames.shape[1] != self.mean_.shape[0]:
            raise ValueError(
                f"frames have {frames.shape[1]} values, PCA was fitted on {self.mean_.shape[0]}"
            )
        return (frames - self.mean_) @ self.components_.T

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean_, "components": self.components_}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.mean_, self.components_ = state["mean"], state["components"]


class ConditionDiscretizer:
    """K-means quantiser of condition features (``n_clusters=None``: features used raw).

    When the data hold no more distinct feature rows than ``n_clusters`` (e.g. a discrete
    label), each distinct row is its own centroid: K-means would only duplicate centres.
    """

    def __init__(self, n_clusters: int | None = 64, seed: int = 0) -> None:
        if n_clusters is not None and n_clusters < 1:
            raise ValueError(f"n_clusters must be >= 1 or None, got {n_clusters}")
        self.n_clusters = n_clusters
        self.seed = seed
        self.centroids_: np.ndarray | None = None
        self.fit_seconds: float | None = None

    def fit_predict(self, features: np.ndarray) -> np.ndarray:
        """Fit on ``(N, F)`` features and return each row's condition vector ``(N, F)``."""
        features = np.asarray(features, dtype=np.float32)
        if features.ndim != 2 or len(features) == 0:
            raise ValueError(f"condition features must be (N, F) with N >= 1, got {features.shape}")
        if self.n_clusters is None:
            return features
        start = time.perf_counter()
        distinct, labels = _distinct_rows(features, self.n_clusters)
        if distinct is not None:
            self.centroids_ = distinct
        else:
            rng = np.random.default_rng(self.seed)
            fit_rows = rng.choice(len(features), min(len(features), KMEANS_FIT_SAMPLES), False)
            kmeans = KMeans(self.n_clusters, n_init=1, random_state=self.seed)
            kmeans.fit(features[fit_rows])
            self.centroids_ = kmeans.cluster_centers_.astype(np.float32)
            labels = self.predict_labels(features)
        self.fit_seconds = time.perf_counter() - start
        return self.centroids_[labels]

    def predict_labels(self, features: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """Nearest centroid of each row of ``(N, F)`` features."""
        if self.centroids_ is None:
            raise RuntimeError("ConditionDiscretizer.predict_labels called before fit")
        c = self.centroids_
        c_sq = (c**2).sum(1)
        out = np.empty(len(features), dtype=np.int64)
        for lo in range(0, len(features), chunk):
            x = features[lo : lo + chunk]
            out[lo : lo + chunk] = np.argmin(c_sq[None, :] - 2.0 * x @ c.T, axis=1)
        return out


def _distinct_rows(features: np.ndarray, limit: int) -> tuple[np.ndarray | None, np.ndarray]:
    """``(unique rows, labels)`` if there are at most ``limit`` distinct rows, else ``None``."""
    probe = features[: min(len(features), 10 * limit + 1)]
    if len(np.unique(probe, axis=0)) > limit:
        return None, np.empty(0, dtype=np.int64)
    unique, labels = np.unique(features, axis=0, return_inverse=True)
    if len(unique) > limit:
        return None, np.empty(0, dtype=np.int64)
    return unique, labels.reshape(-1)
