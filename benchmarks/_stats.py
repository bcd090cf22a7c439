"""The statistics the reports state: a mean's spread over seeds, and the two-standard-error
verdict (*above*, *below* or *matches*) between two sets of per-episode values."""

from __future__ import annotations

from typing import Any

import numpy as np


def spread(values: list[float | None]) -> dict[str, Any] | None:
    """Mean, standard deviation and count of the values present; None where none is."""
    present = [v for v in values if v is not None]
    if not present:
        return None
    return {"mean": float(np.mean(present)), "std": float(np.std(present)), "n": len(present)}


def mean_se(values: list[float]) -> dict[str, Any] | None:
    """Mean, standard error of the mean (None for one value) and count."""
    if not values:
        return None
    se = float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None
    return {"mean": float(np.mean(values)), "se": se, "n": len(values)}


def compare(a: list[float], b: list[float]) -> dict[str, Any]:
    """Whether per-episode values ``a`` average above, below or level with ``b``.

    "Level" ("matches") means the means differ by at most two standard errors of the
    difference (sample variances of the episodes, the seeds pooled).
    """
    diff = float(np.mean(a) - np.mean(b))
    se = float(np.sqrt(np.var(a, ddof=1) / len(a) + np.var(b, ddof=1) / len(b)))
    if abs(diff) <= 2 * se or diff == 0:
        verdict = "matches"
    else:
        verdict = "above" if diff > 0 else "below"
    return {
        "a": float(np.mean(a)),
        "b": float(np.mean(b)),
        "diff": diff,
        "two_se": 2 * se,
        "verdict": verdict,
    }
