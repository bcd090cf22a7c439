"""Training batches built in DataLoader workers, so data work overlaps the training step.

A batch depends only on ``(seed, index)``: the same run gives the same batches whatever
``num_workers`` is, and builders (which may solve an assignment per batch) run in parallel
with the optimiser instead of before it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

BatchBuilder = Callable[[np.random.Generator], dict[str, Any]]


class BatchStream(IterableDataset):
    """Yields ``build(rng_b)`` for ``b`` in ``[start, stop)``, ``rng_b`` seeded by ``(seed, b)``.

    With W workers, worker w builds batches w, w + W, ...; the DataLoader interleaves them
    back into order.
    """

    def __init__(self, build: BatchBuilder, seed: int, start: int, stop: int) -> None:
        super().__init__()
        self.build, self.seed, self.start, self.stop = build, seed, start, stop

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info else (0, 1)
        for b in range(self.start + worker, self.stop, n_workers):
            yield self.build(np.random.default_rng([self.seed, b]))


def batch_loader(
    build: BatchBuilder, seed: int, start: int, stop: int, num_workers: int
) -> DataLoader:
    """A DataLoader over `BatchStream` yielding dicts of tensors (numpy arrays converted)."""
    return DataLoader(
        BatchStream(build, seed, start, stop),
        batch_size=None,
        num_workers=num_workers,
        prefetch_factor=4 if num_workers else None,
        worker_init_fn=_single_thread if num_workers else None,
    )


def _single_thread(_: int) -> None:
    # Workers do numpy/scipy work; torch threads there would fight the trainer for cores.
    torch.set_num_threads(1)
