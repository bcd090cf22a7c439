"""Which episodes of a dataset to read: by id, by a split the dataset names, and Diffusion
Policy's validation hold-out.

Episode ids are the numbers the format gives its episodes: LeRobot's ``episode_index``,
robomimic's ``demo_<i>``, a zarr replay buffer's position. A selection is read from the index
alone; the episodes left out are never decoded.

- ``episodes``: ids, as a list or a string of ids and ``start:stop`` ranges (``"0:40,45"``),
  as LeRobot's ``LeRobotDataset(episodes=[...])`` takes them.
- ``split``: a subset the dataset names: LeRobot's ``info["splits"]`` (``{"train": "0:40"}``,
  ids ``start`` .. ``stop - 1``), robomimic's ``mask/<name>`` (``train``, ``valid``,
  MimicGen's ``20_percent``); with ``val_ratio``, ``"train"`` or ``"val"`` of the hold-out.
- ``val_ratio``: hold out that fraction of the episodes chosen as Diffusion Policy's
  ``get_val_mask`` does (at least one each side; ``val_seed`` 42, its datasets' default, picks
  the same episodes as its training runs on the same data).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from agents.datasets.errors import few

#: Diffusion Policy's datasets' default seed of the validation mask.
VAL_SEED = 42
#: The split names of the ``val_ratio`` hold-out.
HOLDOUT_SPLITS = ("train", "val")


def parse_ids(spec: str | Sequence[int]) -> list[int]:
    """``"0:3,7"`` -> ``[0, 1, 2, 7]``; a sequence of ints passes through as a list.

    Raises:
        ValueError: For a part that is neither an int nor ``start:stop`` with start < stop.
    """
    if not isinstance(spec, str):
        return [int(i) for i in spec]
    ids: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        start, sep, stop = part.partition(":")
        try:
            if not sep:
                ids.append(int(part))
                continue
            first, end = int(start), int(stop)
        except ValueError:
            raise ValueError(
                f"episodes {spec!r}: {part!r} is not an id or a start:stop range; expected e.g. "
                "'0:40' or '0,3,7'"
            ) from None
        if first >= end:
            raise ValueError(f"episodes {spec!r}: the range {part!r} is empty (start >= stop)")
        ids.extend(range(first, end))
    return ids


def val_mask(n_episodes: int, val_ratio: float, seed: int = VAL_SEED) -> np.ndarray:
    """Diffusion Policy's validation mask over ``n_episodes``: ``round(n * val_ratio)``
    episodes (at least 1, at most n - 1) drawn without replacement by ``default_rng(seed)``;
    none when ``val_ratio`` is 0."""
    mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0:
        return mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    mask[np.random.default_rng(seed).choice(n_episodes, size=n_val, replace=False)] = True
    return mask


@dataclass(frozen=True)
class Selection:
    """The episodes to read (see the module docstring); the defaults read them all."""

    episodes: str | Sequence[int] | None = None
    split: str | None = None
    val_ratio: float = 0.0
    val_seed: int = VAL_SEED

    def __post_init__(self) -> None:
        if not 0.0 <= self.val_ratio < 1.0:
            raise ValueError(f"val_ratio must lie in [0, 1), got {self.val_ratio}")
        if self.val_ratio and self.split not in HOLDOUT_SPLITS:
            raise ValueError(
                f"val_ratio {self.val_ratio} holds episodes out: choose split 'train' or "
                f"'val' of it, got {self.split!r}"
            )

    def positions(
        self, ids: Sequence[int], splits: Mapping[str, Sequence[int]], where: str
    ) -> list[int]:
        """Positions (into ``ids``, in reading order) of the episodes selected.

        Args:
            ids: Every episode's id, in reading order.
            splits: The dataset's named splits: name -> episode ids.
            where: The dataset, for messages.

        Raises:
            KeyError: For an id the dataset lacks or a split it does not name (listing what
                it has).
            ValueError: If nothing is left to read.
        """
        position = {episode: i for i, episode in enumerate(ids)}
        chosen = list(range(len(ids)))
        if self.episodes is not None:
            wanted = parse_ids(self.episodes)
            missing = [i for i in wanted if i not in position]
            if missing:
                raise KeyError(f"{where} has no episode {few(missing)}; its ids run {_ranges(ids)}")
            chosen = sorted({position[i] for i in wanted})
        if self.split is not None and not self.val_ratio:
            if self.split not in splits:
                raise KeyError(
                    f"{where} names no split {self.split!r}; its splits are "
                    f"{sorted(splits) or 'none'} (or use val_ratio for 'train' / 'val')"
                )
            members = {position[i] for i in splits[self.split] if i in position}
            chosen = [i for i in chosen if i in members]
        if self.val_ratio:
            held = val_mask(len(chosen), self.val_ratio, self.val_seed)
            chosen = [
                i for i, val in zip(chosen, held, strict=True) if val == (self.split == "val")
            ]
        if not chosen:
            raise ValueError(f"{where}: the selection {self} leaves no episode to read")
        return chosen

    def __str__(self) -> str:
        parts = [f"episodes={self.episodes!r}"] if self.episodes is not None else []
        parts += [f"split={self.split!r}"] if self.split is not None else []
        parts += [f"val_ratio={self.val_ratio}, val_seed={self.val_seed}"] if self.val_ratio else []
        return ", ".join(parts) or "all episodes"


def _ranges(ids: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``0..2, 5``."""
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}..{b}" if a != b else str(a) for a, b in runs) or "nowhere (none)"
