"""Feature statistics as LeRobot stores them: per episode (``meta/episodes``' ``stats/*``
columns) and for the whole dataset (``meta/stats.json``), which LeRobot's policies normalise by.

Every statistic is keyed by :data:`STAT_KEYS`. A low-dim feature of width ``D`` has ``(D,)``
values (a scalar column ``(1,)``); an image or video feature per-channel ``(C, 1, 1)`` values of
pixels scaled to [0, 1]; ``count`` is always ``(1,)``, the frames counted.

Images are counted as LeRobot counts them, on a sample: about ``T ** 0.75`` frames of an
episode of ``T``, evenly spaced (all of them up to 100, at most 10,000), each strided down to
about 150 pixels when its longer side is 300 or more; ``count`` is the frames sampled. Their
statistics are exact on that sample, from one 256-bin histogram per channel (LeRobot's
quantiles are approximations of the same).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Quantiles LeRobot keeps beside min / max / mean / std (``q01`` = the 1% quantile).
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILES)

Stats = dict[str, np.ndarray]


def array_stats(values: np.ndarray) -> Stats:
    """Statistics of ``values`` ``(T,)`` or ``(T, D)`` over its rows: ``(1,)`` or ``(D,)`` each."""
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {
        "min": values.min(0),
        "max": values.max(0),
        "mean": values.mean(0),
        "std": values.std(0),
        "count": np.array([len(values)]),
    }
    return stats | {k: np.quantile(values, q, axis=0) for k, q in QUANTILES.items()}


def sample_frames(frames: np.ndarray) -> np.ndarray:
    """The frames of ``frames`` ``(T, H, W, C)`` that `image_stats` counts (module docstring)."""
    total = len(frames)
    count = min(total, max(100, min(int(total**0.75), 10_000)))
    picked = np.round(np.linspace(0, total - 1, count)).astype(int)
    side = max(frames.shape[1:3])
    # A few thousand pixels per frame describe its colours as well as all of them.
    step = side // 150 if side >= 300 else 1
    return frames[picked, ::step, ::step]


def image_stats(frames: np.ndarray) -> Stats:
    """Per-channel statistics of ``frames`` ``(T, H, W, C)`` uint8 (of `sample_frames`), in
    [0, 1]: ``(C, 1, 1)`` each, ``count`` the frames sampled."""
    if frames.dtype != np.uint8 or frames.ndim != 4:
        raise ValueError(f"expected (T, H, W, C) uint8 frames, got {frames.shape} {frames.dtype}")
    frames = sample_frames(frames)
    levels = np.arange(256, dtype=np.float64)
    columns: dict[str, list[float]] = {k: [] for k in STAT_KEYS if k != "count"}
    for channel in range(frames.shape[-1]):
        counts = np.bincount(frames[..., channel].ravel(), minlength=256).astype(np.float64)
        total = counts.sum()
        present = np.flatnonzero(counts)
        mean = counts @ levels / total
        cumulative = np.cumsum(counts) / total
        columns["min"].append(levels[present[0]])
        columns["max"].append(levels[present[-1]])
        columns["mean"].append(mean)
        columns["std"].append(np.sqrt(max(counts @ (levels - mean) ** 2 / total, 0.0)))
        for key, q in QUANTILES.items():  # the first level whose cumulative share reaches q
            columns[key].append(levels[np.searchsorted(cumulative, q - 1e-12)])
    stats = {k: np.asarray(v).reshape(-1, 1, 1) / 255.0 for k, v in columns.items()}
    stats["count"] = np.array([len(frames)])
    return {k: stats[k] for k in STAT_KEYS}


def aggregate_stats(episodes: Sequence[Stats]) -> Stats:
    """One feature's statistics over several episodes, weighted by their counts.

    min / max / mean / std are those of all the frames together; each quantile is the
    count-weighted mean of the episodes' quantiles (LeRobot's ``stats.json`` rule), an
    approximation of the quantile of all the frames.
    """
    if not episodes:
        raise ValueError("no episode statistics to aggregate")
    counts = np.array([float(s["count"][0]) for s in episodes])
    total = counts.sum()

    def weighted(key: str) -> np.ndarray:
        stacked = np.stack([s[key] for s in episodes])
        return np.tensordot(counts, stacked, axes=1) / total

    mean = weighted("mean")
    spread = [s["std"] ** 2 + (s["mean"] - mean) ** 2 for s in episodes]
    stats = {
        "min": np.min([s["min"] for s in episodes], axis=0),
        "max": np.max([s["max"] for s in episodes], axis=0),
        "mean": mean,
        "std": np.sqrt(np.tensordot(counts, np.stack(spread), axes=1) / total),
        "count": np.array([int(total)]),
    }
    return stats | {k: weighted(k) for k in QUANTILES}
