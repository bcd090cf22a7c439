"""Flow-matching training batches: targets, coupled noise and flow times, built off the trainer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.data import WindowDataset
from agents.flow.coupling import Coupling


@dataclass
class FlowBatchBuilder:
    """``build(rng)`` -> ``obs``, ``actions`` (x1), ``noise`` (x0 paired row by row), ``t``.

    Attributes:
        windows: the training samples.
        coupling: how noise rows are paired with targets.
        conditions: ``(n_samples, C)`` condition vector of each sample (COT only, else None).
        batch_size: B; a batch never repeats a sample unless the set is smaller than B.
    """

    windows: WindowDataset
    coupling: Coupling
    conditions: np.ndarray | None
    batch_size: int

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        n = len(self.windows)
        samples = rng.choice(n, self.batch_size, replace=n < self.batch_size)
        batch = self.windows.batch(samples)
        x1 = batch["actions"]
        x0 = rng.standard_normal(x1.shape, dtype=np.float32)
        batch["t"] = rng.random(len(samples), dtype=np.float32)
        # The coupling draws from rng last, so every coupling sees the same x0, x1 and t.
        cond = None if self.conditions is None else self.conditions[samples]
        batch["noise"] = self.coupling.couple(x0, x1, cond, rng)
        return batch
