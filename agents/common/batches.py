"""Training batches built in DataLoader workers, so data work overlaps the training step.

A batch depends only on ``(seed, index)``: the same run gives the same batches whatever
``num_workers`` is, and builders (which may solve an assignment per batch) run in parallel
with the optimiser instead of before it.

A builder may declare ``batches_per_build = m`` (default 1): one call then returns ``m``
consecutive batches at once, their rows stacked, and the stream splits them evenly. The
flows use it to couple noise with targets over more rows than one gradient batch holds.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

BatchBuilder = Callable[[np.random.Generator], dict[str, Any]]


class BatchStream(IterableDataset):
    """Yields batch ``b`` for ``b`` in ``[start, stop)``.

    Batch ``b`` is part ``b % m`` of ``build(rng_g)``, ``g = b // m``, ``rng_g`` seeded by
    ``(seed, g)``, with ``m = build.batches_per_build`` (1: batch ``b`` is ``build(rng_b)``).
    With W workers, worker w yields batches w, w + W, ...; the DataLoader interleaves them
    back into order. A worker keeps its last build, so with one worker each build runs once.
    """

    def __init__(self, build: BatchBuilder, seed: int, start: int, stop: int) -> None:
        super().__init__()
        self.build, self.seed, self.start, self.stop = build, seed, start, stop
        self.batches_per_build = int(getattr(build, "batches_per_build", 1))
        if self.batches_per_build < 1:
            raise ValueError(f"batches_per_build must be >= 1, got {self.batches_per_build}")

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info else (0, 1)
        m = self.batches_per_build
        last_group, built = None, None
        for b in range(self.start + worker, self.stop, n_workers):
            group, part = divmod(b, m)
            if group != last_group:
                last_group, built = group, self.build(np.random.default_rng([self.seed, group]))
            yield built if m == 1 else split_rows(built, part, m)


def split_rows(batch: Any, part: int, parts: int) -> Any:
    """Part ``part`` of ``parts`` equal row blocks of every array in a (nested) batch dict."""
    if isinstance(batch, dict):
        return {k: split_rows(v, part, parts) for k, v in batch.items()}
    rows = len(batch)
    if rows % parts:
        raise ValueError(f"a build of {rows} rows does not split into {parts} equal batches")
    size = rows // parts
    return batch[part * size : (part + 1) * size]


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
