"""Flow-matching training batches: targets, coupled noise and flow times, built off the trainer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.common.distributed import Shard, shard_rows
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
        shard: ``(rank, world_size)``: build only this rank's rows of the B-row batch
            (`agents.common.distributed`); the coupling pairs within them.
        time_beta: ``(a, b)`` of the flow times' Beta distribution, or None for uniform.
    """

    windows: WindowDataset
    coupling: Coupling
    conditions: np.ndarray | None
    batch_size: int
    shard: Shard = (0, 1)
    time_beta: tuple[float, float] | None = None

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        n, rows = len(self.windows), shard_rows(self.batch_size, self.shard)
        # Every rank draws the whole batch's randomness and keeps its rows of it.
        samples = rng.choice(n, self.batch_size, replace=n < self.batch_size)[rows]
        batch = self.windows.batch(samples)
        x1 = batch["actions"]
        x0 = rng.standard_normal((self.batch_size, *x1.shape[1:]), dtype=np.float32)[rows]
        if self.time_beta is None:
            t = rng.random(self.batch_size, dtype=np.float32)
        else:
            t = rng.beta(*self.time_beta, size=self.batch_size).astype(np.float32)
        batch["t"] = t[rows]
        # The coupling draws from rng last, so every coupling sees the same x0, x1 and t.
        cond = None if self.conditions is None else self.conditions[samples]
        batch["noise"] = self.coupling.couple(x0, x1, cond, rng)
        return batch
