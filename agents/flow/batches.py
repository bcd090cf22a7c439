"""Flow-matching training batches: targets, coupled noise and flow times, built off the trainer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.common.distributed import Shard, shard_rows
from agents.data import WindowDataset
from agents.flow.cluster_draw import ClusterDraw
from agents.flow.coupling import Coupling
from agents.prefix import draw_known


@dataclass
class FlowBatchBuilder:
    """``build(rng)`` -> ``obs``, ``actions`` (x1), ``noise`` (x0 paired row by row), ``t``.

    Attributes:
        windows: the training samples.
        coupling: how noise rows are paired with targets.
        conditions: ``(n_samples, C)`` condition vector of each sample (COT only, else None).
        batch_size: B, the gradient batch.
        shard: ``(rank, world_size)``: build only this rank's rows of each B-row batch
            (`agents.common.distributed`); the coupling pairs within them.
        time_beta: ``(a, b)`` of the flow times' Beta distribution, or None for uniform.
        coupling_batch_size: C, a multiple of B (None: B). One call draws C rows, couples
            them all together and returns them as ``C / B`` consecutive gradient batches
            (`batches_per_build`), so the assignment pairs within C rows while every row is
            still trained once. A build never repeats a sample unless the set has fewer
            than C.
        prefix_rows: With > 0, ``n_known`` too: each row's known prefix (`agents.prefix`).
        rows_per_cluster: m: draw each batch as ``B / m`` groups of m rows of one COT
            cluster (`agents.flow.cluster_draw`; every row still uniform over the samples),
            so the coupling pairs within clusters that hold several rows. None: rows drawn
            uniformly without replacement.
    """

    windows: WindowDataset
    coupling: Coupling
    conditions: np.ndarray | None
    batch_size: int
    shard: Shard = (0, 1)
    time_beta: tuple[float, float] | None = None
    coupling_batch_size: int | None = None
    prefix_rows: int = 0
    rows_per_cluster: int | None = None

    def __post_init__(self) -> None:
        size = self.coupling_batch_size
        if size is not None and (size < self.batch_size or size % self.batch_size):
            raise ValueError(
                f"coupling_batch_size must be a multiple of batch_size {self.batch_size}, "
                f"got {size}"
            )
        self._cluster_draw = None
        m = self.rows_per_cluster
        if m is not None:
            if self.conditions is None:
                raise ValueError("rows_per_cluster groups rows by COT condition; got no conditions")
            if m < 1 or self.batch_size % m:
                raise ValueError(
                    f"rows_per_cluster must divide batch_size {self.batch_size}, got {m}"
                )
            self._cluster_draw = ClusterDraw.from_conditions(self.conditions, m)

    @property
    def batches_per_build(self) -> int:
        """Gradient batches in one build, ``C / B`` (see `agents.common.batches`)."""
        return (self.coupling_batch_size or self.batch_size) // self.batch_size

    def __call__(self, rng: np.random.Generator) -> dict[str, Any]:
        n, draw = len(self.windows), self.batch_size * self.batches_per_build
        # Every rank draws the whole build's randomness and keeps its rows of each batch.
        local = shard_rows(self.batch_size, self.shard)
        rows = (
            np.arange(0, draw, self.batch_size)[:, None] + np.arange(local.start, local.stop)
        ).reshape(-1)
        if self._cluster_draw is None:
            samples = rng.choice(n, draw, replace=n < draw)[rows]
        else:
            samples = self._cluster_draw(rng, draw)[rows]
        batch = self.windows.batch(samples)
        x1 = batch["actions"]
        x0 = rng.standard_normal((draw, *x1.shape[1:]), dtype=np.float32)[rows]
        if self.time_beta is None:
            t = rng.random(draw, dtype=np.float32)
        else:
            t = rng.beta(*self.time_beta, size=draw).astype(np.float32)
        batch["t"] = t[rows]
        # The coupling draws from rng last, so every coupling sees the same x0, x1 and t.
        cond = None if self.conditions is None else self.conditions[samples]
        batch["noise"] = self.coupling.couple(x0, x1, cond, rng)
        if self.prefix_rows:
            batch["n_known"] = draw_known(rng, draw, self.prefix_rows)[rows]
        return batch
